"""slam_service.io.camera_yaml: strict reader with file:line errors, and an exact writer.

Oracle for the writer: PyYAML's own safe_load of the written text gives the same numbers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.io.camera_yaml import (
    CameraConfig,
    CameraYamlError,
    format_camera_yaml,
    parse_camera_yaml,
    read_camera_yaml,
    write_camera_yaml,
)

SEVEN_SCENES = """\
# 7-Scenes calibration (of the depth camera)
model: pinhole
width: 640
height: 480
fu: 585.0
fv: 585.0
cu: 320.0
cv: 240.0
skew: 0.0
distortion: {model: radtan, k1: 0.0, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0}
depth_scale: 1000.0   # depth image value per metre
depth_invalid: [0, 65535]
"""

BASE = "model: pinhole\nwidth: 640\nheight: 480\nfu: 500.0\nfv: 501.0\ncu: 320.0\ncv: 240.0\n"


def test_reads_the_shared_format() -> None:
    c = parse_camera_yaml(SEVEN_SCENES, "camera.yaml")
    assert c.camera == CameraModel(640, 480, 585.0, 585.0, 320.0, 240.0, 0.0, RadTan(0.0, 0.0, 0.0, 0.0, 0.0))
    assert c.depth_scale == 1000.0 and c.depth_invalid == (0, 65535) and c.T_b_c is None


def test_defaults_and_fisheye() -> None:
    c = parse_camera_yaml(BASE, "c.yaml")
    assert c.camera.distortion is None and c.camera.skew == 0.0 and c.depth_scale is None
    c = parse_camera_yaml(BASE + "distortion: {model: radtan, k1: -0.1, k2: 0.01}\n", "c.yaml")
    assert c.camera.distortion == RadTan(k1=-0.1, k2=0.01)  # the notes' 2.1 radial model
    fish = (
        BASE.replace("pinhole", "fisheye")
        + "distortion: {model: equidistant, k1: 0.1, k2: 0.0, k3: 0, k4: -1e-3}\n"
    )
    c = parse_camera_yaml(fish, "c.yaml")
    assert c.camera.distortion == Equidistant(0.1, 0.0, 0.0, -1e-3)  # "1e-3" (a YAML 1.1 string) is a number


@pytest.mark.parametrize(
    "form",
    [
        "T_b_c: [[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]]\n",
        "T_b_c: [0, -1, 0, 0.1, 1, 0, 0, 0.2, 0, 0, 1, 0.3, 0, 0, 0, 1]\n",
        "T_b_c:\n  rows: 4\n  cols: 4\n  data: [0, -1, 0, 0.1, 1, 0, 0, 0.2, 0, 0, 1, 0.3, 0, 0, 0, 1]\n",
    ],
)
def test_T_b_c_forms(form: str) -> None:
    c = parse_camera_yaml(BASE + form, "c.yaml")
    expected = np.array([[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1.0]])
    assert c.T_b_c is not None and np.array_equal(c.T_b_c, expected)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (BASE.replace("fv: 501.0\n", ""), r"c.yaml: required field 'fv' is missing"),
        (BASE + "focal: 3\n", r"c.yaml:8: field 'focal': unknown field"),
        (BASE + "fu: 3.0\n", r"c.yaml:8: field 'fu' appears twice \(first on line 4\)"),
        (BASE.replace("width: 640", "width: 640.5"), r"c.yaml:2: field 'width': must be an integer"),
        (BASE.replace("width: 640", "width: true"), r"c.yaml:2: field 'width': must be an integer"),
        (BASE.replace("height: 480", "height: 0"), r"c.yaml:3: field 'height': must be > 0"),
        (BASE.replace("fu: 500.0", "fu: -5.0"), r"c.yaml:4: field 'fu': must be > 0"),
        (BASE.replace("cu: 320.0", "cu: .nan"), r"c.yaml:6: field 'cu': must be a finite number"),
        (BASE.replace("cv: 240.0", "cv: abc"), r"c.yaml:7: field 'cv': must be a finite number, got 'abc'"),
        (BASE.replace("pinhole", "omni"), r"c.yaml:1: field 'model': must be 'pinhole' or 'fisheye'"),
        (
            BASE + "distortion: {model: plumb_bob, k1: 0}\n",
            r"c.yaml:8: field 'distortion.model': must be radtan",
        ),
        (
            BASE + "distortion: {model: equidistant, k1: 0, k2: 0, k3: 0, k4: 0}\n",
            r"does not go with model 'pinhole'",
        ),
        (BASE.replace("pinhole", "fisheye"), r"'distortion' is required for model 'fisheye'"),
        (
            BASE + "distortion: {model: radtan, k1: 0}\n",
            r"c.yaml:8: required field 'distortion.k2' is missing",
        ),
        (
            BASE + "distortion:\n  model: radtan\n  k1: 0\n  k2: 0\n  k5: 1\n",
            r"c.yaml:12: field 'distortion.k5': unknown",
        ),
        (
            BASE + "distortion:\n  model: radtan\n  k1: 0\n  k2: [1]\n",
            r"c.yaml:11: field 'distortion.k2': must be a finite",
        ),
        (BASE + "depth_scale: 0\n", r"c.yaml:8: field 'depth_scale': must be > 0"),
        (BASE + "depth_invalid: [0, 1.5]\n", r"c.yaml:8: field 'depth_invalid': must be a list of integers"),
        (BASE + "T_b_c: [1, 0, 0]\n", r"c.yaml:8: field 'T_b_c': must have 16 numbers, got 3"),
        (
            BASE + "T_b_c: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]\n",
            r"c.yaml:8: field 'T_b_c': rotation block is not orthonormal",
        ),
        (
            BASE + "T_b_c: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]\n",
            r"c.yaml:8: field 'T_b_c': last row must be \[0, 0, 0, 1\]",
        ),
        (BASE + "T_b_c:\n  rows: 3\n  data: []\n", r"c.yaml:9: field 'T_b_c.rows': must be 4"),
        (BASE + "skew: [\n", r"c.yaml:9: invalid YAML"),
        ("", r"c.yaml: empty YAML document"),
        ("- 1\n- 2\n", r"c.yaml: field '\(document\)': must be a mapping"),
    ],
)
def test_errors_name_file_line_and_field(text: str, message: str) -> None:
    with pytest.raises(CameraYamlError, match=message):
        parse_camera_yaml(text, "c.yaml")


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-0.5, max_value=0.5, allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=1e-3, max_value=1e5, allow_nan=False, allow_infinity=False)


@st.composite
def configs(draw: st.DrawFn) -> CameraConfig:
    kind = draw(st.sampled_from(["none", "radtan", "equidistant"]))
    distortion: RadTan | Equidistant | None = None
    if kind == "radtan":
        distortion = RadTan(*(draw(small) for _ in range(5)))
    elif kind == "equidistant":
        distortion = Equidistant(*(draw(small) for _ in range(4)))
    camera = CameraModel(
        draw(st.integers(1, 10_000)),
        draw(st.integers(1, 10_000)),
        draw(positive),
        draw(positive),
        draw(finite),
        draw(finite),
        draw(small),
        distortion,
    )
    T = None
    if draw(st.booleans()):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([draw(small), draw(small), draw(small)]).as_matrix()
        T[:3, 3] = [draw(finite), draw(finite), draw(finite)]
    return CameraConfig(
        camera=camera,
        depth_scale=draw(st.none() | positive),
        depth_invalid=tuple(draw(st.lists(st.integers(0, 65535), max_size=3))),
        T_b_c=T,
    )


@settings(max_examples=200, deadline=None)
@given(configs())
def test_writer_round_trips_exactly(config: CameraConfig) -> None:
    text = format_camera_yaml(config, comment="written by a test\nsecond line")
    back = parse_camera_yaml(text, "w.yaml")
    assert back.camera == config.camera  # float fields compare exactly
    assert back.depth_scale == config.depth_scale and back.depth_invalid == config.depth_invalid
    if config.T_b_c is None:
        assert back.T_b_c is None
    else:
        assert back.T_b_c is not None and np.array_equal(back.T_b_c, config.T_b_c)
    # independent reader: PyYAML sees floats (not strings) with the same values
    raw = yaml.safe_load(text)
    assert isinstance(raw["fu"], float) and raw["fu"] == config.camera.fu
    assert raw["cu"] == config.camera.cu and raw["skew"] == config.camera.skew
    if config.camera.distortion is not None:
        assert all(isinstance(v, float) for k, v in raw["distortion"].items() if k != "model")
        assert raw["distortion"]["k1"] == config.camera.distortion.k1


def test_small_floats_are_written_as_yaml_floats() -> None:
    config = CameraConfig(CameraModel(10, 10, 1e-5, 1e20, 0.0, -3e-7, 0.0, RadTan(k1=1e-12)))
    raw = yaml.safe_load(format_camera_yaml(config))
    assert raw["fu"] == 1e-5 and raw["fv"] == 1e20 and raw["cv"] == -3e-7 and raw["distortion"]["k1"] == 1e-12
    assert all(isinstance(raw[k], float) for k in ("fu", "fv", "cv"))
    assert not math.isnan(raw["fu"])


def test_field_comments_end_their_lines_and_read_back() -> None:
    config = parse_camera_yaml(SEVEN_SCENES, "c.yaml")
    notes = {"depth_scale": "depth image value per metre", "fu": "px"}
    text = format_camera_yaml(config, comment="head", field_comments=notes)
    lines = text.splitlines()
    assert lines[0] == "# head"
    assert [line for line in lines if "   # " in line] == [
        f"fu: {config.camera.fu!r}   # px",
        f"depth_scale: {config.depth_scale!r}   # depth image value per metre",
    ]
    back = parse_camera_yaml(text, "w.yaml")
    assert back.camera == config.camera and back.depth_scale == config.depth_scale
    assert text.replace("   # px", "").replace("   # depth image value per metre", "") == format_camera_yaml(
        config, comment="head"
    )
    with pytest.raises(ValueError, match="unknown fields"):
        format_camera_yaml(config, field_comments={"focal": "x"})


def test_write_and_read_file(tmp_path: Path) -> None:
    config = parse_camera_yaml(SEVEN_SCENES, "c.yaml")
    p = tmp_path / "camera.yaml"
    write_camera_yaml(p, config, "a comment", {"depth_invalid": "no measurement"})
    assert p.read_text() == format_camera_yaml(config, "a comment", {"depth_invalid": "no measurement"})
    back = read_camera_yaml(p)
    assert back.camera == config.camera and back.depth_invalid == (0, 65535)
    assert [q.name for q in tmp_path.iterdir()] == ["camera.yaml"]  # no temporary file left
    with pytest.raises(CameraYamlError, match="no such file"):
        read_camera_yaml(tmp_path / "missing.yaml")
