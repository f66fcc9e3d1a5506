"""The Fast DDS profile of the receiving participants (the demo's estimator and monitor, the bag
recorder): the shared-memory transport with a deep port queue.

Fast DDS's default SHM port queue holds 512 descriptors, shared by all readers of a
participant: a burst from a late publisher (a plant catching up, 0.3 s of 5 topics at 500 Hz)
overflows it while the receiving threads wait for a core, and samples are lost.  The profile
keeps SHM (4 MB segments, 8192 descriptors) and UDPv4 as the only transports.  It is used only
when the user has no Fast DDS profile file of their own and the RMW is Fast DDS (Jazzy's
default).
"""
from __future__ import annotations

import os
from pathlib import Path

FASTDDS_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>flexobs_shm</transport_id>
      <type>SHM</type>
      <segment_size>4194304</segment_size>
      <port_queue_capacity>8192</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>flexobs_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="flexobs_deep_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>flexobs_shm</transport_id>
        <transport_id>flexobs_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""
#: the environment variables naming a Fast DDS profile file (the first one is set here)
PROFILE_KEYS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def deep_queue_wanted(env=None) -> bool:
    """True unless the user has a Fast DDS profile file of their own or another RMW."""
    env = os.environ if env is None else env
    return not (any(env.get(k) for k in PROFILE_KEYS)
                or env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp")


def write_deep_queue_profile(path: Path) -> str:
    """Write the profile to ``path``; returns its path as a string (for the environment)."""
    Path(path).write_text(FASTDDS_XML)
    return str(path)
