"""The device's motion, in stages with no Zenoh, no threads and no bus: what the motor
service, the twin, the benches and the tests share.

- `model`: the motion model of a device (`Motion`) and a move as the drives will run it
  (`Execution`);
- `prediction`: the curve the drives will trace for a path and a strategy (the drive model,
  segment by segment or streamed);
- `smooth`: the jerk-limited reference the `smooth` strategy streams;
- `budget`: the execution tube's radius, part by part (`RadiusBudget`);
- `compile`: a requested path to a move certified in its tube, or a refusal
  (`compile_move`);
- `runner`: which targets go out at each control cycle (`MoveRunner`);
- `monitor`: each reading against the predicted curve, and the drives' torques
  (`MoveMonitor`, `TorqueRule`: a `Trip` or None).
"""
