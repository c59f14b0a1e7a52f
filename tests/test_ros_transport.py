"""The Fast DDS profile the ROS 2 nodes load (no ROS needed: it is a file and an environment rule)."""

import xml.etree.ElementTree as ET

from lasersteer.ros import FASTDDS_PROFILE, use_large_frame_transport

NS = {"d": "http://www.eprosima.com"}


def test_the_profile_sends_a_full_hd_frame_as_one_shared_memory_message():
    root = ET.parse(FASTDDS_PROFILE).getroot()
    shm = [t for t in root.iterfind(".//d:transport_descriptor", NS) if t.findtext("d:type", None, NS) == "SHM"]
    assert len(shm) == 1
    segment = int(shm[0].findtext("d:segment_size", None, NS))
    message = int(shm[0].findtext("d:maxMessageSize", None, NS))
    assert message >= 1920 * 1080 * 3 + 4096  # a bgr8 frame and its header, unfragmented
    assert segment >= 2 * message  # a writer keeps more than one frame in flight
    participant = root.find(".//d:participant", NS)
    assert participant.get("is_default_profile") == "true"
    used = [e.text for e in participant.iterfind(".//d:userTransports/d:transport_id", NS)]
    declared = [t.findtext("d:transport_id", None, NS) for t in root.iterfind(".//d:transport_descriptor", NS)]
    assert sorted(used) == sorted(declared) and "UDPv4" in {t.findtext("d:type", None, NS)
                                                           for t in root.iterfind(".//d:transport_descriptor", NS)}
    assert participant.findtext(".//d:useBuiltinTransports", None, NS) == "false"


def test_the_profile_is_used_only_where_nobody_chose_one():
    env = {}
    assert use_large_frame_transport(env) and env["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
    for chosen in ({"FASTDDS_DEFAULT_PROFILES_FILE": "/lab/profile.xml"},
                   {"FASTRTPS_DEFAULT_PROFILES_FILE": "/lab/profile.xml"},
                   {"FASTDDS_BUILTIN_TRANSPORTS": "LARGE_DATA"},
                   {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        env = dict(chosen)
        assert not use_large_frame_transport(env)
        assert env == chosen
    assert use_large_frame_transport({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"})
