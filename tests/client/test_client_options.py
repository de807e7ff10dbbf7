"""ExtractOptions.scales: parsed from numbers or "1,0.71,0.5", sent as one query parameter, checked on the client."""

from __future__ import annotations

import pytest

from glfeat_client import ExtractOptions
from glfeat_client.cli import build_parser
from glfeat_contract.options import MAX_SCALES, parse_scales


@pytest.mark.parametrize("value", [(1, 0.5), [1.0, 0.5], "1,0.5", " 1 , 0.5 "])
def test_scales_from_numbers_or_text(value):
    opts = ExtractOptions(scales=value)
    assert opts.scales == (1.0, 0.5)
    assert opts.query() == {"scales": "1.0,0.5"}


@pytest.mark.parametrize(
    "value", ["", "a,b", "1,,x", (0.0,), (5.0,), (1.0, 1.0), "-1", tuple(0.1 * (i + 1) for i in range(MAX_SCALES + 1)),
              (True,), "nan"],
)  # fmt: skip
def test_bad_scales_raise_before_any_request(value):
    with pytest.raises(ValueError, match="scales"):
        ExtractOptions(scales=value)


def test_unset_scales_are_not_sent():
    assert "scales" not in ExtractOptions(max_keypoints=10).query()


def test_the_cli_takes_scales_as_a_flag():
    parser = build_parser()
    args = parser.parse_args(["extract", "images", "--out", "f.h5", "--scales", "1,0.7071,0.5"])
    assert args.scales == (1.0, 0.7071, 0.5)
    assert parse_scales(",".join(str(s) for s in args.scales)) == args.scales


def test_sfm_refines_principal_points_unless_told_not_to():
    parser = build_parser()
    assert parser.parse_args(["sfm", "images", "--out", "sfm"]).refine_principal_point is True
    args = parser.parse_args(["sfm", "images", "--out", "sfm", "--no-refine-principal-point"])
    assert args.refine_principal_point is False


def test_sfm_extracts_its_own_keypoint_count_unless_told():
    from glfeat_client import sfm

    assert sfm._sfm_extract_options(None).max_keypoints == sfm.SFM_MAX_KEYPOINTS
    assert sfm._sfm_extract_options(ExtractOptions(resize=640)) == ExtractOptions(
        resize=640, max_keypoints=sfm.SFM_MAX_KEYPOINTS
    )
    assert sfm._sfm_extract_options(ExtractOptions(max_keypoints=2048)).max_keypoints == 2048
    assert sfm._sfm_extract_options(ExtractOptions(preset="glfeat-n2048")) == ExtractOptions(preset="glfeat-n2048")
