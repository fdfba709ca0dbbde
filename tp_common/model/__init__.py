"""The shared model floor: what both sites know of the robot and its world.

The drive limiter (:mod:`.drive`), the robot's geometry and URDF (:mod:`.robot`),
the room and its walking people (:mod:`.room`) and its renderer
(:mod:`.render`), the network's delay and loss models (:mod:`.delays`,
:mod:`.loss`). The remote simulates with them, the channel impairs with them,
the operator predicts and renders with them, and the lab runs them offline:
each is written once, here. Nothing here imports a process room.
"""
