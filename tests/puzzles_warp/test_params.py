"""ClipParams: the paper's defaults, documentation of every field, validation, JSON round trip."""

from __future__ import annotations

import json
import math

import pydantic
import pytest

from puzzles_warp.errors import InputError
from puzzles_warp.params import ClipParams


def test_defaults_are_the_papers():
    """DESIGN.md section 2 / paper section 4.1 and the 2D-augmentation appendix."""
    p = ClipParams()
    assert p.eta == 0.1
    assert p.tau == 0.2
    assert p.rho == 0.7
    assert p.theta_valid_deg == 100.0
    assert p.theta_range_deg == (30.0, 90.0)
    assert p.affine_rotation_deg == 45.0
    assert p.affine_shift == 0.2
    assert p.affine_scale == (0.8, 1.0)
    assert p.perspective_distortion == 0.1
    # The paper applies RandomAffine to every view, RandomPerspective "with a low probability", and
    # fixed intrinsics "more often" than varying ones.
    assert p.affine_prob == 1.0
    assert 0.0 < p.perspective_prob < 0.5
    assert p.fixed_intrinsics_prob > 0.5
    assert p.resolution == (224, 224) and p.num_views == 8


def test_every_field_is_documented():
    fields = ClipParams.model_fields
    assert len(fields) >= 30
    for name, info in fields.items():
        assert info.description and len(info.description.split()) >= 4, f"{name} has no description"
    # And the schema a service publishes carries them.
    schema = ClipParams.model_json_schema()
    for name in fields:
        assert schema["properties"][name].get("description"), name


def test_parse_passes_none_and_instances():
    assert ClipParams.parse(None) == ClipParams()
    p = ClipParams(num_views=3)
    assert ClipParams.parse(p) is p
    assert ClipParams.parse({"num_views": 3, "resolution": [48, 64]}).resolution == (48, 64)


def test_frozen():
    p = ClipParams()
    with pytest.raises(pydantic.ValidationError):
        p.num_views = 3


@pytest.mark.parametrize(
    "data, field",
    [
        ({"num_views": 0}, "params.num_views"),
        ({"num_views": 1025}, "params.num_views"),
        ({"num_views": 2.5}, "params.num_views"),
        ({"num_views": "many"}, "params.num_views"),
        # No lax coercion: true is not 1 and "8" is not 8.
        ({"num_views": True}, "params.num_views"),
        ({"num_views": "8"}, "params.num_views"),
        ({"rotation_prob": "0.5"}, "params.rotation_prob"),
        ({"resolution": [64, "64"]}, "params.resolution"),
        ({"box_scale": [0.3, False]}, "params.box_scale"),
        ({"resolution": [0, 64]}, "params.resolution.0"),
        ({"resolution": [64, 9000]}, "params.resolution.1"),
        ({"resolution": [64]}, "params.resolution.1"),
        # Each side within 8192 but a view over 2**24 pixels (the kernels' exact-count limit).
        ({"resolution": [4097, 4096]}, "params.resolution"),
        ({"resolution": [8192, 8192]}, "params.resolution"),
        ({"eta": 1.5}, "params.eta"),
        ({"tau": -0.1}, "params.tau"),
        ({"rho": math.nan}, "params.rho"),
        ({"box_scale": [0.0, 0.5]}, "params.box_scale.0"),
        ({"theta_range_deg": [30, 200]}, "params.theta_range_deg.1"),
        ({"theta_sigma_deg": -1}, "params.theta_sigma_deg"),
        ({"affine_shift": 1.5}, "params.affine_shift"),
        ({"box_candidates": 0}, "params.box_candidates"),
        ({"coverage_samples": 1}, "params.coverage_samples"),
        ({"splat_radius": 9}, "params.splat_radius"),
        ({"overlap_stride": 0}, "params.overlap_stride"),
        ({"fixed_focal_scale": 0}, "params.fixed_focal_scale"),
        # Positive but degenerate: boxes below 1 % of the frame, focal or affine scales near zero
        # would reach the kernels as cameras that are not finite in float32.
        ({"box_scale": [1e-20, 1e-20]}, "params.box_scale.0"),
        ({"box_scale": [0.005, 0.5]}, "params.box_scale.0"),
        ({"fixed_focal_scale": 1e-100}, "params.fixed_focal_scale"),
        ({"affine_scale": [1e-40, 1.0]}, "params.affine_scale.0"),
        ({"affine_scale": [0.01, 0.02]}, "params.affine_scale.0"),
        ({"no_such_field": 1}, "params.no_such_field"),
    ],
)
def test_invalid_values_give_input_error_with_field(data, field):
    with pytest.raises(InputError) as ei:
        ClipParams.parse(data)
    assert ei.value.field == field
    assert ei.value.message.startswith(field.removeprefix("params.") + ":")


@pytest.mark.parametrize(
    "name, bounds",
    [("box_scale", [0.9, 0.3]), ("iou_first", [0.8, 0.5]), ("iou_last", [0.4, 0.1]),
     ("theta_range_deg", [90, 30]), ("affine_scale", [1.0, 0.8])],
)
def test_reversed_bounds_rejected(name, bounds):
    with pytest.raises(InputError) as ei:
        ClipParams.parse({name: bounds})
    assert ei.value.field is not None and ei.value.field.startswith("params")
    assert f"{name}: lower bound" in ei.value.message


def test_box_scale_above_one_rejected():
    with pytest.raises(InputError) as ei:
        ClipParams.parse({"box_scale": [0.5, 1.2]})
    assert "box_scale" in ei.value.message


def test_reversed_bounds_field_names_the_parameter():
    with pytest.raises(InputError) as ei:
        ClipParams.parse({"box_scale": [0.9, 0.3]})
    assert ei.value.field == "params.box_scale"


@pytest.mark.parametrize("data", [{"affine_scale": [0.8, math.inf]}, {"fixed_focal_scale": math.inf}])
def test_non_finite_values_rejected(data):
    with pytest.raises(InputError):
        ClipParams.parse(data)


def test_non_object_rejected():
    for bad in ([1, 2], "x", 3):
        with pytest.raises(InputError) as ei:
            ClipParams.parse(bad)
        assert ei.value.field == "params"


def test_json_round_trip():
    p = ClipParams(num_views=5, resolution=(48, 64), box_scale=(0.4, 0.8), fixed_focal_scale=1.0,
                   splat_radius=2, overlap_depth_threshold=None, theta_range_deg=(10.0, 20.0))
    text = json.dumps(p.model_dump(mode="json"))
    q = ClipParams.parse(json.loads(text))
    assert q == p
    assert q.model_dump() == p.model_dump()
    # Defaults too, and the JSON holds every field.
    d = ClipParams().model_dump(mode="json")
    assert set(d) == set(ClipParams.model_fields)
    assert ClipParams.parse(json.loads(json.dumps(d))) == ClipParams()


def test_copies_with_updates_are_validated():
    p = ClipParams(num_views=4)
    q = p.model_copy(update={"resolution": (32, 48)})
    assert q.resolution == (32, 48) and q.num_views == 4 and p.resolution == (224, 224)
    assert p.model_copy() == p
    with pytest.raises(InputError) as e:
        p.model_copy(update={"num_views": 0})
    assert e.value.field == "params.num_views"
