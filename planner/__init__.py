"""Planning side of qspm: geometry, kinematics, collision, the validity checker and the aspect A3.

OMPL's split: `kinematics` is the state space, `validity` the one checker, `aspect` its
precomputed grid; planners (a later issue) take any of them.
"""
