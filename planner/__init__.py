"""Planning side of qspm, in OMPL's split: `kinematics` is the state space, `validity` the one
checker, `aspect` A3 as a grid with its screen; `planners/` holds the planners behind one
interface, `certify` the exact certifier, `api` the one-call pipeline over them."""
