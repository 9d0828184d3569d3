"""The NatNet codec against real Motive captures (tests/data/natnet) and its own builders."""

from __future__ import annotations

import csv
import itertools
import json
import random
import re
import struct
from pathlib import Path

import pytest

from hardware.rospo import natnet
from hardware.rospo.natnet import (
    AnalogData,
    CameraDescription,
    Connect,
    Discovery,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    KeepAlive,
    LabeledMarker,
    MarkerSet,
    MarkerSetDescription,
    MessageString,
    ModelDefinitions,
    NatNetError,
    Request,
    RequestFrameOfData,
    RequestModelDef,
    Response,
    RigidBody,
    RigidBodyDescription,
    RigidBodyMarker,
    RigidBodyMarkerDescription,
    ServerInfo,
    Skeleton,
    SkeletonDescription,
    UnrecognizedRequest,
    build_packet,
    parse_packet,
)

DATA = Path(__file__).parent / "data" / "natnet"  # tests/data/README.md: origin and licences

F32_REL = 1e-6  # expected values are float32 printed to ~7 significant digits

# The NatNet version of each capture (SERVERINFO of the same session where there is one; the
# README's table otherwise).
FRAME_FILES = {
    "natnet_decode_rs/frame-motive-1.5.0-001.bin": (2, 5),
    "natnet_decode_rs/frame-motive-1.5.0-002.bin": (2, 5),
    "python_optirx/frame-motive-1.6b2-001.bin": (2, 6),
    "python_optirx/frame-motive-1.6b2-002.bin": (2, 6),
    "natnet_decode_rs/frame-motive-1.7.2-001.bin": (2, 7),
    "natnet_decode_rs/frame-motive-1.7.2-002.bin": (2, 7),
    "natnet_decode_rs/frame-motive-1.9.0-001.bin": (2, 9),
    "natnet_decode_rs/frame-motive-1.9.0-002.bin": (2, 9),
    "python_natnet/mocapframe_packet_v2.bin": (2, 10),
    "python_natnet/mocapframe_packet_v3.bin": (3, 0),
    "python_natnet/mocapframe_packet_occluded_v3.bin": (3, 0),
    "synthetic/frame_v4_1_five_rigid_bodies.SYNTHETIC.bin": (4, 1),
}
MODELDEF_FILES = {
    "python_natnet/modeldef_packet_v2.bin": (2, 10),
    "python_natnet/modeldef_packet_v3.bin": (3, 0),
    "python_natnet/modeldef_packet_v3_2.bin": (3, 0),
    "python_natnet/modeldef_packet_skeleton_v3.bin": (3, 0),
}
OTHER_FILES = [
    "natnet_decode_rs/frame-motive-1.5.0-000.bin",
    "natnet_decode_rs/frame-motive-1.7.2-000.bin",
    "natnet_decode_rs/frame-motive-1.9.0-000.bin",
    "python_optirx/frame-motive-1.6b2-000.bin",
    "python_natnet/serverinfo_packet_v2.bin",
    "python_natnet/serverinfo_packet_v3.bin",
    "python_natnet/connect_packet_v2.bin",
    "python_natnet/connect_packet_v3.bin",
    "python_natnet/discovery_packet_v3.bin",
    "python_natnet/echorequest_packet_v3.bin",
    "python_natnet/echoresponse_packet_v3.bin",
    "python_natnet/requestmodeldef_packet_v2.bin",
    "python_natnet/requestmodeldef_packet_v3.bin",
]
ALL_FILES = {**FRAME_FILES, **MODELDEF_FILES, **{f: (3, 0) for f in OTHER_FILES}}


def raw(name: str) -> bytes:
    return (DATA / name).read_bytes()


@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads((DATA / "expected_values.json").read_text())


def approx_seq(values, rel: float = F32_REL, abs_: float = 1e-9):
    return pytest.approx(list(values), rel=rel, abs=abs_)


def check_rigid_body(rb: RigidBody, exp: dict, abs_: float | None = None) -> None:
    rel, tol = (F32_REL, 1e-9) if abs_ is None else (0.0, abs_)
    assert rb.id == exp["id"]
    assert list(rb.position) == approx_seq(exp["pos"], rel, tol)
    if "rot_xyzw" in exp:
        assert list(rb.orientation) == approx_seq(exp["rot_xyzw"], rel, tol)
    if "mean_error" in exp:
        assert rb.mean_error == pytest.approx(exp["mean_error"], rel=rel, abs=tol)
    if "params" in exp:
        assert rb.params == exp["params"]
    if "tracking_valid" in exp:
        assert rb.tracking_valid is exp["tracking_valid"]


def check_labeled(lm: LabeledMarker, exp: dict, abs_: float | None = None) -> None:
    rel, tol = (F32_REL, 1e-9) if abs_ is None else (0.0, abs_)
    assert (lm.model_id, lm.marker_id) == (exp["model_id"], exp["marker_id"])
    assert list(lm.position) == approx_seq(exp["pos"], rel, tol)
    assert lm.size == pytest.approx(exp["size"], rel=rel, abs=tol)
    for flag in ("occluded", "point_cloud_solved", "model_solved", "has_model", "unlabeled"):
        if flag in exp:
            assert getattr(lm, flag) is exp[flag], flag
    if "active" in exp:
        assert lm.active is exp["active"]
    if "params" in exp:
        assert lm.params == exp["params"]
    if "residual" in exp:
        assert lm.residual == pytest.approx(exp["residual"], rel=F32_REL)


def frame(name: str) -> FrameOfData:
    message = parse_packet(raw(name), FRAME_FILES[name])
    assert isinstance(message, FrameOfData)
    return message


# --------------------------------------------------------------------------------------------
# Real captures against expected_values.json
# --------------------------------------------------------------------------------------------


def test_every_capture_has_expectations_and_decodes(expected: dict) -> None:
    listed = " ".join(expected)
    for name in ALL_FILES:
        stem = name.rsplit("-", 1)[0] if "frame-motive" in name else name
        assert stem in listed or name in listed, f"{name} has no entry in expected_values.json"
        data = raw(name)
        message = parse_packet(data, ALL_FILES[name])
        mid = struct.unpack_from("<H", data)[0]
        entry = expected.get(name)
        if entry and "message_id" in entry:
            assert mid == entry["message_id"]
        if entry and "total_len" in entry:
            assert len(data) == entry["total_len"]
        assert type(message).__name__  # decoded to one of our messages, not an exception


def test_frame_v3(expected: dict) -> None:
    exp = expected["python_natnet/mocapframe_packet_v3.bin"]
    f = frame("python_natnet/mocapframe_packet_v3.bin")
    assert f.frame_number == exp["frame_number"]
    assert len(f.marker_sets) == exp["markersets"]
    assert len(f.other_markers) == exp["other_markers_count"]
    assert list(f.other_markers[0]) == approx_seq(exp["other_markers_first"])
    assert list(f.other_markers[-1]) == approx_seq(exp["other_markers_last"])
    assert len(f.rigid_bodies) == len(exp["rigid_bodies"])
    for rb, rb_exp in zip(f.rigid_bodies, exp["rigid_bodies"], strict=True):
        check_rigid_body(rb, rb_exp)
    assert len(f.skeletons) == exp["skeletons"]
    assert len(f.labeled_markers) == exp["labeled_markers_count"]
    check_labeled(f.labeled_markers[0], exp["labeled_marker_0"])
    check_labeled(f.labeled_markers[5], exp["labeled_marker_5"])
    assert len(f.force_plates) == exp["force_plates"]
    assert len(f.devices) == exp["devices"]
    assert (f.timecode, f.timecode_subframe) == (exp["timecode"], exp["timecode_sub"])
    assert f.timestamp == exp["timestamp"]  # float64 on the wire: exact
    assert f.stamp_camera_mid_exposure == exp["stamp_camera_mid_exposure"]
    assert f.stamp_data_received == exp["stamp_data_received"]
    assert f.stamp_transmit == exp["stamp_transmit"]
    assert f.params == exp["frame_params"]
    assert f.is_recording is exp["is_recording"]
    assert f.tracked_models_changed is exp["tracked_models_changed"]
    assert f.software_latency is None and f.precision_timestamp_secs is None
    assert (
        raw("python_natnet/mocapframe_packet_v3.bin")[-4:].hex()
        == exp["trailing_end_of_data_tag_hex"]
    )


def test_frame_v3_occluded(expected: dict) -> None:
    exp = expected["python_natnet/mocapframe_packet_occluded_v3.bin"]
    f = frame("python_natnet/mocapframe_packet_occluded_v3.bin")
    assert f.frame_number == exp["frame_number"]
    assert [[m.name, len(m.markers)] for m in f.marker_sets] == exp["markersets"]
    assert list(f.marker_sets[0].markers[0]) == approx_seq(exp["markerset_FakeTree_marker_0"])
    for rb, rb_exp in zip(f.rigid_bodies, exp["rigid_bodies"], strict=True):
        check_rigid_body(rb, rb_exp)
    assert [[lm.model_id, lm.marker_id, lm.params] for lm in f.labeled_markers] == exp[
        "labeled_markers_model_marker_params"
    ]
    assert f.timestamp == pytest.approx(exp["timestamp"], abs=1e-9)
    assert f.stamp_camera_mid_exposure == exp["stamp_camera_mid_exposure"]
    assert f.stamp_data_received == exp["stamp_data_received"]
    assert f.stamp_transmit == exp["stamp_transmit"]
    # The occluded marker (1) is missing from the labelled list; the others are the markers of
    # the FakeTree set at the same index (what python_natnet's client fill-in relies on).
    fill = exp["test_expectation_after_client_fill_in"]
    fake_tree = f.marker_sets[0].markers
    assert len(fake_tree) == fill["labelled_markers"]
    present = {lm.marker_id for lm in f.labeled_markers}
    missing = [
        i for i, occluded in zip(fill["marker_ids"], fill["occluded"], strict=True) if occluded
    ]
    assert sorted(present) == sorted(set(fill["marker_ids"]) - set(missing))
    assert fill["positions_equal_markerset_FakeTree"]
    for lm in f.labeled_markers:
        assert lm.position == fake_tree[lm.marker_id - 1]


def test_frame_v2_10_with_skeleton(expected: dict) -> None:
    exp = expected["python_natnet/mocapframe_packet_v2.bin"]
    f = frame("python_natnet/mocapframe_packet_v2.bin")
    tol = 0.005  # the upstream test's tolerance; values are given to 2 d.p.
    assert f.frame_number == exp["frame_number"]
    assert [m.name for m in f.marker_sets] == exp["markerset_names"]
    for rb, rb_exp in zip(f.rigid_bodies, exp["rigid_bodies"], strict=True):
        check_rigid_body(rb, rb_exp, abs_=tol)
    # pre-3.0 rigid bodies carry their markers: the same points as their marker set
    rb_markers = f.rigid_bodies[0].markers
    assert [m.position for m in rb_markers] == list(f.marker_sets[0].markers)
    assert [m.id for m in rb_markers] == [1, 2, 3]
    (sk_exp,) = exp["skeletons"]
    (sk,) = f.skeletons
    assert (sk.id, len(sk.bones)) == (sk_exp["id"], sk_exp["bones"])
    check_rigid_body(sk.bones[0], sk_exp["bone_0"], abs_=tol)
    check_rigid_body(sk.bones[20], sk_exp["bone_20"], abs_=tol)
    assert sk.bones[0].id == (sk.id << 16) | 1
    assert len(f.labeled_markers) == exp["labeled_markers_count"]
    check_labeled(f.labeled_markers[0], exp["labeled_marker_0"], abs_=tol)
    check_labeled(f.labeled_markers[43], exp["labeled_marker_43"], abs_=tol)
    assert all(lm.residual is None for lm in f.labeled_markers)  # residual is 3.0+
    assert len(f.force_plates) == exp["force_plates"]
    assert len(f.devices) == exp["devices"]
    assert (f.timecode, f.timecode_subframe) == (exp["timecode"], exp["timecode_sub"])
    assert f.timestamp == pytest.approx(exp["timestamp"], abs=tol)
    assert f.is_recording is exp["is_recording"]
    assert f.tracked_models_changed is exp["tracked_models_changed"]
    extra = exp["decoded_extra"]
    assert f.software_latency == pytest.approx(extra["software_latency_field_float"], rel=F32_REL)
    assert f.timestamp == extra["timestamp_exact"]
    assert len(f.other_markers) == extra["other_markers_count"]
    assert (
        raw("python_natnet/mocapframe_packet_v2.bin")[-4:].hex()
        == extra["trailing_end_of_data_tag_hex"]
    )
    assert f.stamp_camera_mid_exposure is None  # 3.0+ only


def test_server_info_v3_and_v2(expected: dict) -> None:
    for name in (
        "python_natnet/serverinfo_packet_v3.bin",
        "python_natnet/serverinfo_packet_v2.bin",
    ):
        exp = expected[name]
        info = parse_packet(raw(name))
        assert isinstance(info, ServerInfo)
        assert info.app_name == exp["app_name"]  # garbage after the NUL is ignored
        assert list(info.app_version) == exp["app_version"]
        assert list(info.natnet_version) == exp["natnet_version"]
        assert info.clock_frequency_hz == exp["high_resolution_clock_frequency"]
        if "data_port" in exp:
            assert info.data_port == exp["data_port"]
            assert info.multicast is exp["multicast"]
            assert info.multicast_address == exp["multicast_address"]
        else:
            assert exp["connection_info"] is None
            assert info.data_port is None and info.multicast is None


@pytest.mark.parametrize(
    "name",
    [
        "natnet_decode_rs/frame-motive-1.5.0-000.bin",
        "natnet_decode_rs/frame-motive-1.7.2-000.bin",
        "natnet_decode_rs/frame-motive-1.9.0-000.bin",
    ],
)
def test_server_info_natnet_2(expected: dict, name: str) -> None:
    exp = expected[name]
    info = parse_packet(raw(name))
    assert isinstance(info, ServerInfo)
    assert exp["message_id"] == natnet.MessageId.SERVERINFO
    assert info.app_name == exp["name"]
    assert list(info.app_version) == exp["version"]
    assert list(info.natnet_version) == exp["natnet_version"]
    # the version the session's frames are parsed with comes from here
    frame_name = name.replace("-000.bin", "-001.bin")
    assert info.natnet_version[:2] == FRAME_FILES[frame_name]


def test_connect_discovery_echo_requestmodeldef(expected: dict) -> None:
    for name, kind in (
        ("python_natnet/connect_packet_v3.bin", Connect),
        ("python_natnet/connect_packet_v2.bin", Connect),
        ("python_natnet/discovery_packet_v3.bin", Discovery),
    ):
        exp = expected[name]
        message = parse_packet(raw(name))
        assert isinstance(message, kind)
        assert message.app_name == exp["name"]
        assert list(message.app_version) == exp["version1"]
        assert list(message.natnet_version) == exp["version2"]
        assert build_packet(message) == raw(name)  # NatNetLib zero-pads its name buffer
    req = parse_packet(raw("python_natnet/echorequest_packet_v3.bin"))
    assert req == EchoRequest(expected["python_natnet/echorequest_packet_v3.bin"]["timestamp"])
    exp = expected["python_natnet/echoresponse_packet_v3.bin"]
    resp = parse_packet(raw("python_natnet/echoresponse_packet_v3.bin"))
    assert resp == EchoResponse(exp["request_timestamp"], exp["received_timestamp"])
    for name in (
        "python_natnet/requestmodeldef_packet_v3.bin",
        "python_natnet/requestmodeldef_packet_v2.bin",
    ):
        assert expected[name]["payload"] == "empty"
        assert parse_packet(raw(name)) == RequestModelDef()
        assert natnet.build_request_modeldef() == raw(name)
    assert natnet.build_echo_request(req.client_stamp) == raw(
        "python_natnet/echorequest_packet_v3.bin"
    )
    assert natnet.build_echo_response(resp.client_stamp, resp.server_ticks) == raw(
        "python_natnet/echoresponse_packet_v3.bin"
    )


def test_modeldef_v3(expected: dict) -> None:
    defs = parse_packet(raw("python_natnet/modeldef_packet_v3.bin"), (3, 0))
    assert isinstance(defs, ModelDefinitions) and defs.complete
    models = expected["python_natnet/modeldef_packet_v3.bin"]["models"]
    assert len(defs.descriptions) == len(models)
    for d, exp in zip(defs.descriptions, models, strict=True):
        if exp["type"] == "rigid_body":
            assert isinstance(d, RigidBodyDescription)
            assert (d.name, d.id, d.parent_id) == (exp["name"], exp["id"], exp["parent_id"])
            assert list(d.offset) == exp["offset"]
            assert len(d.markers) == len(exp["marker_positions"])
            for m, pos in zip(d.markers, exp["marker_positions"], strict=True):
                assert list(m.position) == approx_seq(pos)
            assert [m.active_label for m in d.markers] == exp["required_active_labels"]
        else:
            assert isinstance(d, MarkerSetDescription)
            assert (d.name, list(d.marker_names)) == (exp["name"], exp["marker_names"])
    assert defs.rigid_body_ids == {"RaceQuad": 2}


def _summary(d: natnet.Description) -> tuple:
    if isinstance(d, RigidBodyDescription):
        return ("rigid_body", d.name, d.id)
    if isinstance(d, MarkerSetDescription):
        return ("markerset", d.name, len(d.marker_names))
    if isinstance(d, SkeletonDescription):
        return ("skeleton", d.name, d.id, len(d.bones))
    if isinstance(d, CameraDescription):
        return ("camera", d.name)
    return ("other", d.type, d.name)


def test_modeldef_cameras_skeletons_v2(expected: dict) -> None:
    # The expectations are prose; this is what each line states.
    statements = {
        "python_natnet/modeldef_packet_v3_2.bin": [
            ("rigid_body", "crossbow", 54),
            ("markerset", "crossbow", None),
            ("markerset", "all", None),
            ("camera", "Prime 13 #28108"),
            ("camera", "Prime 13 #28107"),
            ("camera", "Prime 13 #28105"),
            ("camera", "Prime 13 #28106"),
        ],
        "python_natnet/modeldef_packet_skeleton_v3.bin": [
            ("skeleton", "Skeleton 002", 3, 21),
            ("markerset", "Skeleton 002", 37),
            ("markerset", "all", 37),
        ],
        "python_natnet/modeldef_packet_v2.bin": [
            ("rigid_body", "RigidBody 1", 1),
            ("markerset", "RigidBody 1", 3),
            ("skeleton", "Karlie", 4, 21),
            ("markerset", "Karlie", 37),
            ("markerset", "all", 40),
        ],
    }
    for name, wanted in statements.items():
        prose = expected[name]["models"]
        assert len(prose) == len(wanted)
        for line, want in zip(prose, wanted, strict=True):
            assert line.startswith(want[0]) and want[1] in line
        defs = parse_packet(raw(name), MODELDEF_FILES[name])
        assert isinstance(defs, ModelDefinitions) and defs.complete
        got = [_summary(d) for d in defs.descriptions]
        for g, want in zip(got, wanted, strict=True):
            assert g[: len(want)] == tuple(w if w is not None else g[i] for i, w in enumerate(want))
    skeleton = parse_packet(raw("python_natnet/modeldef_packet_skeleton_v3.bin"), (3, 0)).skeletons[
        0
    ]
    assert skeleton.bones[0].name == "Skeleton 002_Hip"
    assert skeleton.bones[-1].name == "Skeleton 002_RToe"
    v2 = parse_packet(raw("python_natnet/modeldef_packet_v2.bin"), (2, 10))
    rb = v2.rigid_bodies[0]
    assert (rb.parent_id, rb.offset, rb.markers) == (-1, (0.0, 0.0, 0.0), ())
    assert v2.marker_sets[0].marker_names == ("Marker1", "Marker2", "Marker3")
    cams = parse_packet(raw("python_natnet/modeldef_packet_v3_2.bin"), (3, 0)).cameras
    for cam in cams:  # "orientation 4*float32 (x,y,z,w)": unit quaternions
        assert sum(c * c for c in cam.orientation) == pytest.approx(1.0, abs=1e-5)


def test_natnet_2_5_frames(expected: dict) -> None:
    exp = expected["natnet_decode_rs/frame-motive-1.5.0-00{1,2}.bin"]
    frames = [frame(f"natnet_decode_rs/frame-motive-1.5.0-00{i}.bin") for i in (1, 2)]
    assert [f.frame_number for f in frames] == exp["frame_numbers"]
    for f in frames:
        assert [m.name for m in f.marker_sets] == exp["markerset_names"]
        assert len(f.other_markers) == exp["other_markers"]
        assert len(f.rigid_bodies) == exp["rigid_bodies"]
        assert [m.id for m in f.rigid_bodies[0].markers] == exp["rigid_body_marker_ids"]
        assert len(f.skeletons) == exp["skeletons"]
        assert len(f.labeled_markers) == exp["labeled_markers"]
        assert exp["force_plates"] is None and f.force_plates == ()
        assert f.timestamp is exp["timestamp"] is None
        assert exp["is_recording"] is None and f.params is None
        assert f.software_latency is not None  # the 2.5 suffix: latency, timecode, end tag
    f = frames[0]
    for got, want in zip(f.marker_sets[0].markers, exp["markerset_Rigid_Body_1_4dp"], strict=True):
        assert list(got) == approx_seq(want, 0.0, 1e-4)
    for got, want in zip(f.other_markers, exp["other_markers_3dp"], strict=True):
        assert list(got) == approx_seq(want, 0.0, 1e-3)
    check_rigid_body(f.rigid_bodies[0], exp["decoded_rb_001"])
    assert f.rigid_bodies[0].tracking_valid  # no flag before 2.6: taken as valid


def test_natnet_2_6_frames(expected: dict) -> None:
    exp = expected["python_optirx/frame-motive-1.6b2-00{0,1,2}.bin"]
    info = parse_packet(raw("python_optirx/frame-motive-1.6b2-000.bin"))
    assert isinstance(info, ServerInfo)
    assert info.app_name == exp["000"]["name"]
    assert list(info.natnet_version) == exp["000"]["natnet_version"]
    assert exp["000"]["message_id"] == natnet.MessageId.SERVERINFO
    f1 = frame("python_optirx/frame-motive-1.6b2-001.bin")
    f2 = frame("python_optirx/frame-motive-1.6b2-002.bin")
    assert f1.frame_number == exp["001"]["frame_number"]
    assert f1.timestamp == exp["001"]["timestamp_float32"]  # float32 on the wire: exact
    check_rigid_body(f1.rigid_bodies[0], exp["001"]["rb"])
    assert f2.frame_number == exp["002"]["frame_number"]
    assert f2.timestamp == exp["002"]["timestamp_float32"]
    assert f1.params is not None and f1.rigid_bodies[0].params is not None


def test_natnet_2_7_frames(expected: dict) -> None:
    exp = expected["natnet_decode_rs/frame-motive-1.7.2-00{1,2}.bin"]
    frames = [frame(f"natnet_decode_rs/frame-motive-1.7.2-00{i}.bin") for i in (1, 2)]
    numbers = [f.frame_number for f in frames]
    assert set(numbers) <= set(exp["frame_numbers_in"]) and numbers[1] == numbers[0] + 1
    for f in frames:
        assert [m.name for m in f.marker_sets] == exp["markerset_names"]
        assert len(f.other_markers) == exp["other_markers"]
        assert len(f.rigid_bodies) == exp["rigid_bodies"]
        assert [m.id for m in f.rigid_bodies[0].markers] == exp["rigid_body_marker_ids"]
        assert len(f.labeled_markers) == exp["labeled_markers"]
        assert (f.timestamp is not None) is exp["timestamp_present"]
    f = frames[0]
    for got, want in zip(f.marker_sets[0].markers, exp["markerset_Rigid_Body_1_4dp"], strict=True):
        assert list(got) == approx_seq(want, 0.0, 1e-4)
    for got, want in zip(f.other_markers, exp["other_markers_3dp"], strict=True):
        assert list(got) == approx_seq(want, 0.0, 1e-3)
    d = exp["decoded_001"]
    assert f.frame_number == d["frame_number"]
    assert f.timestamp == pytest.approx(d["timestamp"], abs=1e-9)
    check_rigid_body(f.rigid_bodies[0], d["rb"])


def test_natnet_2_9_frames(expected: dict) -> None:
    exp = expected["natnet_decode_rs/frame-motive-1.9.0-00{1,2}.bin"]
    frames = [frame(f"natnet_decode_rs/frame-motive-1.9.0-00{i}.bin") for i in (1, 2)]
    assert [f.frame_number for f in frames] == exp["frame_numbers"]
    for f in frames:
        assert [m.name for m in f.marker_sets] == exp["markerset_names"]
        assert len(f.other_markers) == exp["other_markers"]
        assert len(f.rigid_bodies) == exp["rigid_bodies"]
        assert [m.id for m in f.rigid_bodies[0].markers] == exp["rigid_body_marker_ids"]
        assert len(f.labeled_markers) == exp["labeled_markers"]
        assert f.force_plates == ()
    # "force-plate count present": without it (2.8 layout) the frame does not parse
    assert exp["force_plates_present"]
    with pytest.raises(NatNetError):
        parse_packet(raw("natnet_decode_rs/frame-motive-1.9.0-001.bin"), (2, 8))
    f = frames[0]
    for got, want in zip(f.marker_sets[0].markers, exp["markerset_Triangle_4dp"], strict=True):
        assert list(got) == approx_seq(want, 0.0, 1e-4)
    d = exp["decoded_001"]
    assert f.timestamp == pytest.approx(d["timestamp"], abs=1e-9)
    check_rigid_body(f.rigid_bodies[0], d["rb"])


def test_synthetic_4_1_frame() -> None:
    exp = json.loads(
        (DATA / "synthetic/frame_v4_1_five_rigid_bodies.SYNTHETIC.expected.json").read_text()
    )
    name = "synthetic/frame_v4_1_five_rigid_bodies.SYNTHETIC.bin"
    assert tuple(exp["natnet_version"]) == FRAME_FILES[name]
    f = frame(name)
    assert f.frame_number == exp["frame_number"]
    assert f.timestamp == exp["timestamp"]
    assert f.stamp_camera_mid_exposure == exp["stamp_camera_mid_exposure"]
    assert f.stamp_data_received == exp["stamp_data_received"]
    assert f.stamp_transmit == exp["stamp_transmit"]
    assert f.precision_timestamp_secs == exp["precision_timestamp_secs"]
    assert f.precision_timestamp_frac_secs == exp["precision_timestamp_frac_secs"]
    assert f.params == exp["params"]
    assert f.tracked_models_changed is exp["tracked_models_changed"]
    assert f.is_recording is exp["is_recording"]
    assert len(f.rigid_bodies) == len(exp["rigid_bodies"])
    for rb, rb_exp in zip(f.rigid_bodies, exp["rigid_bodies"], strict=True):
        check_rigid_body(rb, rb_exp)
    # the same bytes read as 3.x (no list sizes) must fail, not give nonsense
    with pytest.raises(NatNetError):
        parse_packet(raw(name), (3, 1))


@pytest.mark.parametrize("name", sorted(FRAME_FILES))
def test_wrong_version_layouts_are_rejected(name: str) -> None:
    """A frame read with a version of another layout never parses (the zero-tag check)."""
    layout_of = {
        (2, 5): "2.3-2.5",
        (2, 6): "2.6",
        (2, 7): "2.7-2.8",
        (2, 9): "2.9-2.10",
        (2, 10): "2.9-2.10",
        (2, 11): "2.11+",
        (3, 0): "3.0-4.0",
        (4, 0): "3.0-4.0",
        (4, 1): "4.1+",
    }
    own = layout_of[FRAME_FILES[name]]
    for version, layout in layout_of.items():
        if layout != own:
            with pytest.raises(NatNetError):
                parse_packet(raw(name), version)


# --------------------------------------------------------------------------------------------
# The 518-frame session
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session() -> list[dict]:
    path = DATA / "python_natnet/derived/traffic_udp_datagrams.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_session_frames_match_decoded_csv(session: list[dict], expected: dict) -> None:
    frames = [
        parse_packet(bytes.fromhex(d["hex"]), (3, 0)) for d in session if d["message_id"] == 7
    ]
    arrivals = [d["pcap_time_us"] for d in session if d["message_id"] == 7]
    with (DATA / "python_natnet/derived/traffic_frames_decoded.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(frames) == len(rows) == 518
    for f, row, arrival in zip(frames, rows, arrivals, strict=True):
        assert isinstance(f, FrameOfData)
        assert f.frame_number == int(row["frame_number"])
        assert f.timestamp == float(row["timestamp_s"])
        assert f.stamp_camera_mid_exposure == int(row["stamp_camera_mid_exposure_ticks"])
        assert f.stamp_data_received == int(row["stamp_data_received_ticks"])
        assert f.stamp_transmit == int(row["stamp_transmit_ticks"])
        assert arrival == int(row["pcap_arrival_time_us"])
        (rb,) = f.rigid_bodies
        assert rb.id == int(row["rb_id"])
        # the CSV holds the float32 values printed exactly: compare exactly
        assert rb.position == tuple(float(row[k]) for k in "xyz")
        assert rb.orientation == tuple(float(row[k]) for k in ("qx", "qy", "qz", "qw"))
        assert rb.mean_error == float(row["mean_error"])
        assert rb.tracking_valid is (row["tracking_valid"] == "1")
        assert f.params == int(row["frame_params"])
        assert len(f.labeled_markers) == int(row["n_labeled_markers"])
        assert len(f.other_markers) == int(row["n_other_markers"])

    summary = expected["python_natnet/raw/traffic.pcapng"]["frames"]
    numbers = [f.frame_number for f in frames]
    assert (numbers[0], numbers[-1]) == (summary["first"], summary["last"])
    assert sum(b - a - 1 for a, b in itertools.pairwise(numbers)) == summary["gaps"]
    assert frames[0].timestamp == summary["timestamp_first"]
    assert frames[-1].timestamp == pytest.approx(summary["timestamp_last"], abs=1e-9)
    steps = [b.timestamp - a.timestamp for a, b in itertools.pairwise(frames)]
    assert all(s == pytest.approx(summary["timestamp_step"], abs=1e-6) for s in steps)
    assert 1.0 / summary["timestamp_step"] == pytest.approx(summary["rate_hz"], rel=1e-6)
    assert {rb.id for f in frames for rb in f.rigid_bodies} == set(summary["rigid_body_ids"])
    assert (
        all(rb.tracking_valid for f in frames for rb in f.rigid_bodies)
        is summary["tracking_valid_all"]
    )
    ticks = [f.stamp_camera_mid_exposure for f in frames]
    tick_steps = [b - a for a, b in itertools.pairwise(ticks)]
    assert [min(tick_steps), max(tick_steps)] == summary["mid_exposure_tick_step_range"]
    jitter = [b - a for a, b in itertools.pairwise(arrivals)]
    assert [min(jitter), max(jitter)] == summary["arrival_jitter_us_range"]
    for axis in range(3):
        values = [f.rigid_bodies[0].position[axis] for f in frames]
        assert max(values) - min(values) < 0.05e-3  # "stationary; spread < 0.05 mm"


def test_session_commands(session: list[dict], expected: dict) -> None:
    messages = [parse_packet(bytes.fromhex(d["hex"]), (3, 0)) for d in session]
    info = expected["python_natnet/raw/traffic.pcapng"]
    server_infos = [m for m in messages if isinstance(m, ServerInfo)]
    assert server_infos and all(
        s.clock_frequency_hz == info["frames"]["high_res_clock_hz"] for s in server_infos
    )
    assert sum(isinstance(m, Discovery) for m in messages) == 1
    assert sum(isinstance(m, Connect) for m in messages) == 1
    commands = [m.command for m in messages if isinstance(m, Request)]
    assert "FrameRate" in commands and "AnalogSamplesPerMocapFrame" in commands
    assert "TestRequest" in commands and any(c.startswith("service20,-1,") for c in commands)
    # replies in order: FrameRate -> float32 120, AnalogSamplesPerMocapFrame -> int 0,
    # TestRequest -> UNRECOGNIZED_REQUEST
    replies = [m for m in messages if isinstance(m, (Response, UnrecognizedRequest))]
    by_request = dict(zip(commands, replies, strict=True))
    assert by_request["FrameRate"].as_float32() == 120.0
    assert by_request["AnalogSamplesPerMocapFrame"].as_int32() == 0
    assert isinstance(by_request["TestRequest"], UnrecognizedRequest)
    modeldefs = [d for d in session if d["message_id"] == natnet.MessageId.MODELDEF]
    assert [bytes.fromhex(d["hex"]) for d in modeldefs] == [
        raw("python_natnet/modeldef_packet_v3.bin")
    ]
    requests = [m for m in messages if isinstance(m, EchoRequest)]
    responses = [m for m in messages if isinstance(m, EchoResponse)]
    assert len(requests) == len(responses) == 9
    assert [r.client_stamp for r in requests] == [r.client_stamp for r in responses]


def _sample_client_blocks() -> list[dict]:
    """Frames of NaturalPoint's SampleClient console output (an independent decode)."""
    text = (DATA / "python_natnet/raw/SampleClient_output.txt").read_text(errors="replace")
    blocks = []
    for chunk in text.split("FrameID : ")[1:]:
        block: dict = {"frame": int(chunk.split()[0])}
        block["timestamp"] = float(re.search(r"Timestamp : ([\d.]+)", chunk).group(1))
        block["software_ms"] = float(re.search(r"Software latency : ([\d.]+)", chunk).group(1))
        block["system_ms"] = float(re.search(r"System latency : ([\d.]+)", chunk).group(1))
        rb = re.search(
            r"Rigid Body \[ID=(\d+)\s+Error=([\d.]+)\s+Valid=(\d)\]\s+x\ty\tz\tqx\tqy\tqz\tqw\s+"
            r"([-\d.\t ]+)",
            chunk,
        )
        block["rb"] = (int(rb.group(1)), int(rb.group(3)), [float(v) for v in rb.group(4).split()])
        block["labeled"] = [
            (int(a), int(b), int(c), int(d), int(e), float(s), [float(v) for v in p.split(",")])
            for a, b, c, d, e, s, p in re.findall(
                r"ModelID=(\d+), MarkerID=(\d+), Occluded=(\d), PCSolved=(\d), ModelSolved=(\d)\]"
                r" \[size=([\d.]+)\] \[pos=([-\d.,]+)\]",
                chunk,
            )
        ]
        block["other"] = [
            [float(v) for v in m.split()]
            for m in re.findall(r"Other Marker \d+ : ([-\d.\t ]+)\n", chunk)
        ]
        blocks.append(block)
    return blocks


def test_session_against_natnet_sample_client(session: list[dict]) -> None:
    frames = {
        f.frame_number: f
        for f in (
            parse_packet(bytes.fromhex(d["hex"]), (3, 0)) for d in session if d["message_id"] == 7
        )
    }
    blocks = _sample_client_blocks()
    assert len(blocks) == 251
    tol = 0.005 + 1e-9  # printed to 2 d.p.
    freq = 3312787
    for block in blocks:
        f = frames[block["frame"]]
        assert f.timestamp == pytest.approx(block["timestamp"], abs=tol)
        system_ms = (f.stamp_transmit - f.stamp_camera_mid_exposure) / freq * 1e3
        software_ms = (f.stamp_transmit - f.stamp_data_received) / freq * 1e3
        assert system_ms == pytest.approx(block["system_ms"], abs=tol)
        assert software_ms == pytest.approx(block["software_ms"], abs=tol)
        rb_id, valid, pose = block["rb"]
        (rb,) = f.rigid_bodies
        assert (rb.id, rb.tracking_valid) == (rb_id, bool(valid))
        assert list(rb.position + rb.orientation) == approx_seq(pose, 0.0, tol)
        assert len(f.labeled_markers) == len(block["labeled"])
        for lm, (model, marker, occ, pcs, ms, size, pos) in zip(
            f.labeled_markers, block["labeled"], strict=True
        ):
            assert (lm.model_id, lm.marker_id) == (model, marker)
            assert (lm.occluded, lm.point_cloud_solved, lm.model_solved) == (
                bool(occ),
                bool(pcs),
                bool(ms),
            )
            assert lm.size == pytest.approx(size, abs=tol)
            assert list(lm.position) == approx_seq(pos, 0.0, tol)
        assert [list(m) for m in f.other_markers] == [
            approx_seq(m, 0.0, tol) for m in block["other"]
        ]


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted({**FRAME_FILES, **MODELDEF_FILES}))
def test_captures_rebuild_byte_exact(name: str) -> None:
    version = ALL_FILES[name]
    message = parse_packet(raw(name), version)
    assert build_packet(message, version) == raw(name)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def v3(*xs: float) -> tuple[float, float, float]:
    return (f32(xs[0]), f32(xs[1]), f32(xs[2]))


def sample_frame(version: tuple[int, int], precision: bool = True) -> FrameOfData:
    """A frame holding exactly the fields ``version`` carries (the layout table of docs/natnet.md)."""
    v = version
    params = v >= (2, 6)

    def body(i: int) -> RigidBody:
        markers: tuple[RigidBodyMarker, ...] = ()
        if v < (3, 0):
            markers = tuple(
                RigidBodyMarker(
                    v3(i, k, 0.5), k if v >= (2, 0) else None, f32(0.01) if v >= (2, 0) else None
                )
                for k in range(3)
            )
        return RigidBody(
            id=i,
            position=v3(0.1 * i, -0.2, 1.5),
            orientation=(f32(0.1), f32(-0.2), f32(0.3), f32(0.9)),
            mean_error=f32(0.0003) if v >= (2, 0) else None,
            params=(i % 2) if params else None,
            markers=markers,
        )

    return FrameOfData(
        frame_number=4242,
        marker_sets=(MarkerSet("platform", (v3(1, 2, 3), v3(4, 5, 6))), MarkerSet("all", ())),
        other_markers=(v3(0.5, 0.25, -1),),
        rigid_bodies=tuple(body(i) for i in (1, 2, 3)),
        skeletons=(Skeleton(7, (body(7 << 16 | 1),)),) if v >= (2, 1) else (),
        asset_count=1 if v >= (4, 1) else 0,
        asset_data=b"\x01\x02\x03\x04" if v >= (4, 1) else b"",
        labeled_markers=(
            (
                LabeledMarker(
                    (2 << 16) | 5,
                    v3(0.1, 0.2, 0.3),
                    f32(0.014),
                    0x0A if params else None,
                    f32(0.0002) if v >= (3, 0) else None,
                ),
            )
            if v >= (2, 3)
            else ()
        ),
        force_plates=(AnalogData(1, ((f32(1.5), f32(2.5)), ())),) if v >= (2, 9) else (),
        devices=(AnalogData(9, ((f32(-3.0),),)),) if v >= (2, 11) else (),
        software_latency=f32(0.0012) if v < (3, 0) else None,
        timecode=0x01020304,
        timecode_subframe=5,
        timestamp=None if v < (2, 6) else (f32(12.5) if v < (2, 7) else 1234.5678901234),
        stamp_camera_mid_exposure=10**12 if v >= (3, 0) else None,
        stamp_data_received=10**12 + 1000 if v >= (3, 0) else None,
        stamp_transmit=10**12 + 5000 if v >= (3, 0) else None,
        precision_timestamp_secs=1_700_000_000 if v >= (4, 1) and precision else None,
        precision_timestamp_frac_secs=123456 if v >= (4, 1) and precision else None,
        params=(natnet.FRAME_RECORDING | natnet.FRAME_MODELS_CHANGED) if params else None,
    )


VERSIONS = [
    (2, 0),
    (2, 5),
    (2, 6),
    (2, 7),
    (2, 9),
    (2, 10),
    (2, 11),
    (3, 0),
    (3, 1),
    (4, 0),
    (4, 1),
]


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_round_trip(version: tuple[int, int]) -> None:
    f = sample_frame(version)
    data = build_packet(f, version)
    assert parse_packet(data, version) == f
    if version >= (4, 1):
        bare = sample_frame(version, precision=False)
        data_bare = build_packet(bare, version)
        assert len(data) - len(data_bare) == 8
        assert parse_packet(data_bare, version) == bare


@pytest.mark.parametrize("version", [(2, 10), (3, 0), (4, 0), (4, 1), (4, 2)])
def test_model_definitions_round_trip(version: tuple[int, int]) -> None:
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    if version >= (3, 0):
        markers = tuple(
            RigidBodyMarkerDescription(
                v3(0.1 * k, 0, -0.1), k, f"m{k}" if version >= (4, 0) else None
            )
            for k in range(4)
        )
    bodies = [
        RigidBodyDescription(
            name,
            rid,
            -1,
            v3(0, 0.01, 0),
            (0.0, 0.0, 0.0, 1.0) if version >= (4, 2) else None,
            markers,
        )
        for rid, name in ((1, "platform"), (2, "turret 1"), (3, "turret 2"))
    ]
    descriptions: list[natnet.Description] = [
        *bodies,
        MarkerSetDescription("platform", ("Marker1", "Marker2")),
        SkeletonDescription("bob", 4, tuple(bodies[:2])),
    ]
    if version >= (3, 0):
        descriptions.append(CameraDescription("Prime 13 #1", v3(1, 2, 3), (0.0, 0.0, 0.0, 1.0)))
    defs = ModelDefinitions(tuple(descriptions))
    assert parse_packet(build_packet(defs, version), version) == defs
    assert defs.rigid_body_ids == {"platform": 1, "turret 1": 2, "turret 2": 3}


def test_simple_messages_round_trip() -> None:
    messages = [
        Connect("rospo", (0, 1, 0, 0), (3, 1, 0, 0)),
        Discovery("rospo", (0, 1, 0, 0), (4, 1, 0, 0)),
        ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, True, "239.255.42.99"),
        ServerInfo("Motive", (1, 10, 0, 0), (2, 10, 0, 0)),
        Request("FrameRate"),
        Response(struct.pack("<f", 120.0)),
        Response(b""),
        RequestModelDef(),
        RequestFrameOfData(),
        MessageString("hello from Motive"),
        natnet.Disconnect(),
        natnet.Disconnect(by_timeout=True),
        KeepAlive(),
        EchoRequest(2**64 - 1),
        EchoResponse(1, 2**63),
        UnrecognizedRequest(),
    ]
    for m in messages:
        assert parse_packet(build_packet(m)) == m
    assert natnet.build_keepalive() == b"\x0a\x00\x00\x00"
    assert natnet.build_request("FrameRate") == b"\x02\x00\x0a\x00FrameRate\x00"
    # the SDK's PacketClient connects with an empty payload
    assert parse_packet(b"\x00\x00\x00\x00") == Connect()


def test_builders_refuse_what_cannot_be_encoded() -> None:
    with pytest.raises(ValueError):
        natnet.build_request("a\0b")
    with pytest.raises(ValueError):
        natnet.build_connect("x" * 256)
    with pytest.raises(ValueError):
        natnet.build_response(b"\0" * 70000)
    with pytest.raises(NatNetError):
        build_packet(sample_frame((3, 0)), None)


# --------------------------------------------------------------------------------------------
# Malformed datagrams: NatNetError only
# --------------------------------------------------------------------------------------------


def parse_or_error(data: bytes, version: tuple[int, ...] | None) -> str | None:
    """The rejection reason, or None if the datagram parsed; anything else is a bug."""
    try:
        parse_packet(data, version)
    except NatNetError as exc:
        assert exc.reason in natnet.REASONS
        return exc.reason
    return None


def with_length(data: bytes, payload_length: int) -> bytes:
    return data[:2] + struct.pack("<H", payload_length) + data[4:]


STRICT = {**FRAME_FILES, **MODELDEF_FILES}


@pytest.mark.parametrize("name", sorted(ALL_FILES))
def test_truncation_at_every_offset(name: str) -> None:
    data, version = raw(name), ALL_FILES[name]
    for cut in range(len(data)):
        head = data[:cut]
        assert parse_or_error(head, version) == ("too_short" if cut < 4 else "payload_length")
        if cut >= 4 and name in STRICT:
            # header fixed up to match: the structure itself must give the truncation away
            assert parse_or_error(with_length(head, cut - 4), version) is not None, cut


def test_truncated_fixed_size_messages() -> None:
    for name in (
        "python_natnet/serverinfo_packet_v3.bin",
        "python_natnet/echoresponse_packet_v3.bin",
        "python_natnet/echorequest_packet_v3.bin",
        "python_natnet/connect_packet_v3.bin",
    ):
        data = raw(name)
        minimum = {"serverinfo": 283, "echoresponse": 20, "echorequest": 12, "connect": 268}
        need = next(v for k, v in minimum.items() if k in name)
        for cut in range(5, need):
            assert parse_or_error(with_length(data[:cut], cut - 4), (3, 0)) == "bad_length"


@pytest.mark.parametrize("name", sorted(ALL_FILES))
def test_wrong_payload_lengths(name: str) -> None:
    data, version = raw(name), ALL_FILES[name]
    true_length = len(data) - 4
    for wrong in {0, 1, true_length - 1, true_length + 1, 0xFFFF} - {true_length, -1}:
        assert parse_or_error(with_length(data, wrong), version) == "payload_length"


def test_trailing_bytes_and_end_tag() -> None:
    for name in FRAME_FILES:
        data, version = raw(name), FRAME_FILES[name]
        longer = data + b"\0\0\0\0"
        assert parse_or_error(with_length(longer, len(longer) - 4), version) is not None
        tagged = data[:-4] + struct.pack("<i", 1)
        assert parse_or_error(tagged, version) == "end_tag"
    for name in MODELDEF_FILES:
        data = raw(name) + b"\x00"
        assert parse_or_error(with_length(data, len(data) - 4), MODELDEF_FILES[name]) == (
            "trailing_bytes"
        )


def test_oversized_and_negative_counts() -> None:
    f = sample_frame((3, 0))
    f = FrameOfData(frame_number=1, rigid_bodies=f.rigid_bodies[:2])
    data = build_packet(f, (3, 0))
    rb_count_at = 4 + 4 + 4 + 4  # header, frame number, marker-set count, other-marker count
    assert struct.unpack_from("<i", data, rb_count_at)[0] == 2
    for count in (3, 1000, 2**31 - 1, -1, -(2**31)):
        patched = data[:rb_count_at] + struct.pack("<i", count) + data[rb_count_at + 4 :]
        assert parse_or_error(patched, (3, 0)) in ("count_out_of_range", "truncated")
    fewer = data[:rb_count_at] + struct.pack("<i", 1) + data[rb_count_at + 4 :]
    assert parse_or_error(fewer, (3, 0)) is not None  # leftover bytes before the tag
    defs = build_packet(ModelDefinitions((MarkerSetDescription("a", ("x",)),)), (3, 0))
    for count in (2, 10**6, -5):
        patched = defs[:4] + struct.pack("<i", count) + defs[8:]
        assert parse_or_error(patched, (3, 0)) in ("count_out_of_range", "truncated")


def test_4_1_list_sizes_are_checked() -> None:
    name = "synthetic/frame_v4_1_five_rigid_bodies.SYNTHETIC.bin"
    data = raw(name)
    size_at = 4 + 4 + 8 + 8 + 4  # header, frame, marker sets (n, size), others (n, size), rb n
    assert struct.unpack_from("<i", data, size_at)[0] == 5 * 38
    for size in (5 * 38 - 1, 5 * 38 + 1, 5 * 38 + 2, -1, 10**6):
        patched = data[:size_at] + struct.pack("<i", size) + data[size_at + 4 :]
        assert parse_or_error(patched, (4, 1)) is not None, size
    # the precision stamp's presence is read from what is left: 4 extra bytes are neither form
    longer = data[:-6] + b"\0\0\0\0" + data[-6:]
    assert parse_or_error(with_length(longer, len(longer) - 4), (4, 1)) == "trailing_bytes"


def test_model_definitions_stop_cleanly_or_skip_by_size() -> None:
    rb = RigidBodyDescription("platform", 1)
    ms = MarkerSetDescription("platform", ("Marker1",))
    v2 = build_packet(ModelDefinitions((rb, ms)), (2, 10))
    # a third description of a type NatNet 2.x does not define, with no size to skip it by
    unknown = struct.pack("<i", 5) + b"Prime 13\0" + b"\0" * 28
    data = v2[:4] + struct.pack("<i", 3) + v2[8:] + unknown
    defs = parse_packet(with_length(data, len(data) - 4), (2, 10))
    assert isinstance(defs, ModelDefinitions)
    assert defs.descriptions == (rb, ms) and not defs.complete
    # NatNet 4.1: an asset (type 6) is skipped by its size and the rest still parses
    v41 = build_packet(ModelDefinitions((rb, ms)), (4, 1))
    asset = struct.pack("<ii", 6, 7) + b"asset\0\0"
    data = v41[:4] + struct.pack("<i", 3) + v41[8:] + asset
    defs = parse_packet(with_length(data, len(data) - 4), (4, 1))
    assert defs.descriptions == (rb, ms) and defs.skipped_types == (6,) and defs.complete


def test_version_is_required_for_frames_and_modeldefs() -> None:
    assert parse_or_error(raw("python_natnet/mocapframe_packet_v3.bin"), None) == "version_unknown"
    assert parse_or_error(raw("python_natnet/modeldef_packet_v3.bin"), (0, 0)) == "version_unknown"
    assert parse_or_error(b"\x2a\x00\x00\x00", None) == "unknown_message_id"
    assert parse_or_error(b"\x07\x00", (3, 0)) == "too_short"


@pytest.mark.parametrize("name", sorted(STRICT))
def test_byte_corruption_never_crashes(name: str) -> None:
    data, version = bytearray(raw(name)), ALL_FILES[name]
    offsets = list(range(4, len(data)))
    if len(offsets) > 500:  # the 1.6-3 kB captures: a seeded sample keeps this test quick
        offsets = sorted(random.Random(name).sample(offsets, 500))
    for i in offsets:
        for value in (0x00, 0x7F, 0x80, 0xFF):
            corrupted = bytearray(data)
            corrupted[i] = value
            parse_or_error(bytes(corrupted), version)
        # 4-byte windows set to extreme ints hit every count and size field
        for word in (b"\xff\xff\xff\x7f", b"\xff\xff\xff\xff", b"\x00\x00\x00\x80"):
            parse_or_error(bytes(data[:i]) + word + bytes(data[i + 4 :]), version)


def test_random_garbage_never_crashes() -> None:
    rng = random.Random(20240501)
    ids = [int(m) for m in natnet.MessageId] + [15, 99, 255, 65535]
    for _ in range(3000):
        n = rng.randrange(0, 400)
        payload = bytes(rng.getrandbits(8) for _ in range(n))
        parse_or_error(payload, (3, 0))
        framed = struct.pack("<HH", rng.choice(ids), len(payload)) + payload
        for version in ((2, 5), (2, 10), (3, 0), (4, 1)):
            parse_or_error(framed, version)
