"""The 3D branch as two column halves computes exactly the whole branch (fp32, eager)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from inference_server.models.layers import VideoEncoder
from inference_server.video_halves import HalfColumnSum, HalvesPlan, combine_halves, plan_halves


def _branch(height: int, width: int, seed: int = 0) -> VideoEncoder:
    torch.manual_seed(seed)
    video = VideoEncoder(5, height, width, 4, 64, width=0.25, bottleneck=8).eval()
    for m in video.modules():  # non-trivial batch norm, as after training
        if isinstance(m, nn.BatchNorm3d):
            m.running_mean.normal_(0, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return video


def _halves(video: VideoEncoder, x: torch.Tensor, plan: HalvesPlan) -> torch.Tensor:
    left = HalfColumnSum(video.convs, plan.left_input, plan.left_keep)(x)
    right = HalfColumnSum(video.convs, plan.right_input, plan.right_keep)(x)
    return combine_halves(video, left, right, plan)


@pytest.mark.parametrize("size", [(66, 200), (66, 160), (80, 240), (66, 97)])
def test_two_halves_give_the_whole_branch(size):
    video = _branch(*size)
    x = torch.randn(2, 5, 3, *size, generator=torch.Generator().manual_seed(1))
    plan = plan_halves(video, size[1])
    with torch.no_grad():
        torch.testing.assert_close(_halves(video, x, plan), video(x), rtol=1e-5, atol=1e-6)


def test_the_paper_size_split_balances_the_work():
    plan = plan_halves(_branch(66, 200), 200)
    assert plan.output_width == 45
    assert plan.left_keep == (0, 23) and plan.right_keep[1] - plan.right_keep[0] == 22
    # each half reads a little over half the image: the overlap is the halo the padded layers need
    assert plan.left_input == (0, 123) and plan.right_input == (80, 200)


def test_keeping_a_spoiled_column_is_caught():
    """The halo is needed: a half that keeps one column its cut edge spoiled is no longer exact."""
    video = _branch(66, 200)
    x = torch.randn(1, 5, 3, 66, 200, generator=torch.Generator().manual_seed(2))
    good = plan_halves(video, 200)
    bad = HalvesPlan(
        good.left_input, good.right_input, good.left_keep, (good.right_keep[0] - 1, good.right_keep[1]), 44
    )
    with torch.no_grad():
        assert (_halves(video, x, bad) - video(x)).abs().max() > 1e-4


def test_unsupported_branch_shapes_are_refused():
    video = _branch(66, 200)
    video.convs[1][0].padding = (2, 0, 1)  # a padded layer before a strided one
    with pytest.raises(ValueError, match="padded layers"):
        plan_halves(video, 200)
    with pytest.raises(ValueError, match="too narrow"):
        plan_halves(_branch(66, 40), 40)
