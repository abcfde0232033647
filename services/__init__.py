"""Zenoh services: encoder acquisition, motor control, planning with the reset orchestration,
and the recorder; stack.py runs them all (`qspm up`)."""
