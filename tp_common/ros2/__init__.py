"""ROS 2 on the shared floor: message types (messages.py) and, beside them, the rmw_zenoh wire.

Nothing here needs ROS installed: message definitions, CDR and RIHS01 hashes come from
``rosbags``' built-in typestore.
"""

from __future__ import annotations
