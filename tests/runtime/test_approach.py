"""Approach rules on the twin: a release predicted 16 mm off the axis goes straight down where pre-release
arrived when the task's rule is followed (the bias the failure analysis found in the shipped checkpoint)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy.data.labels import ApproachRule
from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin
from metadp_deploy.runtime.episode import EpisodeConfig

pytestmark = pytest.mark.sim

OFFSET = -0.016  # m along x, the release bias of the failure analysis


def biased_release(label: str, pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """``release`` moved ``OFFSET`` along x and turned by 0.1 rad about z (quaternion ``[x, y, z, w]``)."""
    if label != "release":
        return pose
    pose[0] += OFFSET
    half = 0.05
    x1, y1, z1, w1 = 0.0, 0.0, np.sin(half), np.cos(half)
    x2, y2, z2, w2 = pose[3:]
    pose[3:] = [
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ]
    return pose


@pytest.mark.parametrize("approach", [False, True])
def test_a_biased_release_goes_down_the_pre_release_axis(approach: bool, stage_expert: Any) -> None:
    expert = stage_expert(biased_release)
    cfg = TwinRunConfig(
        robot="sim-ur3",
        backend="direct",
        seed=1000,
        episodes=1,
        episode=EpisodeConfig(max_keyposes=6),
        approach=approach,
        inject=expert.attach,
    )
    (res,) = run_twin(cfg, predictor=expert)
    release = next(s for s in res.logs if s.meta_label == "release")
    pre = next(s for s in res.logs if s.meta_label == "pre-release")
    if approach:
        assert res.success, (res.outcome, res.cause, res.reason)
        assert release.approach.startswith("release keeps x, y, orientation of the TCP"), release.approach
        assert release.predicted is not None
        # sent: the pre-release arrival's x, y and orientation with the predicted height
        np.testing.assert_allclose(release.target[:2], pre.target[:2], atol=2e-3)
        assert release.target[2] == pytest.approx(release.predicted[2])
        assert release.predicted[0] - release.target[0] == pytest.approx(OFFSET, abs=2e-3)
    else:
        assert not res.success, res.outcome
        assert release.approach == "" and release.predicted is None
        assert release.target[0] - pre.target[0] == pytest.approx(OFFSET, abs=2e-3)


def test_approach_rule_keeps_the_named_parts() -> None:
    rule = ApproachRule("release", ("x", "orientation"))
    pred = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]
    tcp = [9.0, 8.0, 7.0, 0.0, 0.0, 1.0, 0.0]
    assert rule.apply(pred, tcp).tolist() == [9.0, 2.0, 3.0, 0.0, 0.0, 1.0, 0.0]
    assert ApproachRule("release", ("z",)).apply(pred, tcp).tolist() == [1.0, 2.0, 7.0, 0.0, 0.0, 0.0, 1.0]
    assert pred == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]  # the prediction itself is not changed
    with pytest.raises(ValueError, match=r"expected \(7,\) poses"):
        rule.apply(pred[:3], tcp)
