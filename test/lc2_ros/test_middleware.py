"""The shipped Fast DDS profile: selected only where the user chose nothing."""

from __future__ import annotations

import xml.etree.ElementTree as ET

from lc2_ros.middleware import MIN_FREE_SHM, PROFILE, use_shipped_profile

BIG = 4 * MIN_FREE_SHM


def test_profile_is_chosen_when_nothing_is_set() -> None:
    env: dict[str, str] = {}
    assert use_shipped_profile(env, BIG) == PROFILE
    assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE)}
    env = {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    assert use_shipped_profile(env, BIG) == PROFILE


def test_small_shared_memory_keeps_the_default() -> None:
    env: dict[str, str] = {}
    assert use_shipped_profile(env, 64 << 20) is None and env == {}


def test_user_settings_are_kept() -> None:
    for env in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/my/profile.xml"},
                {"FASTDDS_DEFAULT_PROFILES_FILE": "/my/profile.xml"},
                {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        before = dict(env)
        assert use_shipped_profile(env, BIG) is None
        assert env == before


def test_profile_is_a_default_participant_with_a_large_shm_segment() -> None:
    ns = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(PROFILE).getroot()
    part = root.find("p:participant", ns)
    assert part is not None and part.get("is_default_profile") == "true"
    shm = [t for t in root.iterfind("p:transport_descriptors/p:transport_descriptor", ns)
           if t.findtext("p:type", namespaces=ns) == "SHM"]
    assert int(shm[0].findtext("p:segment_size", namespaces=ns)) >= 8 * 2**20
    used = [t.text for t in part.iterfind("p:rtps/p:userTransports/p:transport_id", ns)]
    assert {"shm_big", "udp"} <= set(used)
