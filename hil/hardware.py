"""Compatibility names: the hardware plumbing moved next to what it builds.

* pose sources: :mod:`hil.sources.factory` (``open_pose_source``,
  ``open_lab_frames``), :mod:`hil.sources.udp_json` (the ``udp-json`` source
  and its signing), :mod:`hil.sources.latest` (``LatestFrame``,
  ``MountCorrection``);
* robot links: :mod:`hil.links` (``open_robot_links``, ``stop_robots``,
  ``ping_robot``).
"""
from .links import open_robot_links, ping_robot, stop_robots  # noqa: F401
from .sources.factory import CameraPoseSource, open_camera_source, open_lab_frames, open_pose_source  # noqa: F401
from .sources.latest import LatestFrame, MountCorrection  # noqa: F401
from .sources.udp_json import (MAC_HEX_LEN, MAX_DATAGRAM, UdpJsonSource, parse_pose_datagram,  # noqa: F401
                               read_pose_key, sign_pose_datagram, verify_pose_datagram)
