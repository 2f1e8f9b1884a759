"""The scripted mover team (teamhoi.bench.mover_script, issue 35): the carry task is
physically solvable by movers in the real CarryEnv, and the hand servo is what limits a pair."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi.bench.mover_script import PHASES, plan_stands, run_script, table_weight
from teamhoi.sim.mover import hand_lift_force
from teamhoi.task import geometry as geo


@pytest.mark.parametrize("kind, size, n", [("box", (2.0, 1.2), 8), ("box", (1.6, 1.6), 2), ("round", (2.0, 2.0), 8)])
def test_stands_put_both_hands_on_perimeter_points(kind, size, n):
    pts, _, _ = geo.perimeter_points(kind, size)
    stands = plan_stands(pts, n)
    assert len(stands) == n
    for s in stands:
        f = np.array([np.cos(s.yaw), np.sin(s.yaw)])
        left = s.root_xy + 0.3 * f + 0.25 * np.array([-f[1], f[0]])
        right = s.root_xy + 0.3 * f - 0.25 * np.array([-f[1], f[0]])
        # within 0.026 m (xy) of its point: 0.03 m below it, a hand under the top is in contact (< 0.04)
        assert np.linalg.norm(left - pts[s.points[0], :2]) < 0.026
        assert np.linalg.norm(right - pts[s.points[1], :2]) < 0.026
    roots = np.stack([s.root_xy for s in stands])
    d = np.linalg.norm(roots[:, None] - roots[None], axis=-1) + np.eye(n) * 9
    assert d.min() >= 0.5


def test_four_movers_carry_the_square_table_to_its_goal():
    r = run_script(4, "square", episodes=1, seed=0)
    assert r.reached.all(), dict(zip(PHASES, r.reached[0]))  # stand, contact, lift, carry, success, set down
    assert r.sr == 1.0


def test_a_pair_lifts_only_with_the_hand_gain():
    # at gain 1 the hand servo's 0.08 m target lead caps each mover's push at 4000 x 0.08 = 320 N
    assert 2 * hand_lift_force(1.0) < table_weight("square") < 2 * hand_lift_force(2.0)
    weak = run_script(2, "square", episodes=1, seed=0, episode_length=400)
    strong = run_script(2, "square", episodes=1, seed=0, episode_length=600, mover_hand_gain=2.0)
    assert weak.sr == 0.0
    assert strong.sr == 1.0


def test_hand_gain_refused_for_the_humanoid():
    from teamhoi.task.env import CarryEnv
    from teamhoi.task.env_config import EnvConfig

    with pytest.raises(ValueError, match="mover_hand_gain"):
        CarryEnv(EnvConfig(body="humanoid", team_size=1, table="square", num_envs=1, mover_hand_gain=2.0))


def test_exploration_noise_of_mover_formation_keeps_a_team_out_of_contact():
    """The measurement behind teamhoi.config MOVER_STAGE_LOG_STD: at std 0.37 (log_std -1)
    the team that knows the task never has every hand in contact; without noise it does."""
    from teamhoi.config import MOVER_CARRY_GRIP_HEIGHT, MOVER_CARRY_HAND_FORWARD

    body = {"mover_hand_gain": 2.0, "mover_hand_forward": MOVER_CARRY_HAND_FORWARD}
    body["mover_grip_height"] = MOVER_CARRY_GRIP_HEIGHT
    quiet = run_script(2, "square", episodes=2, seed=0, episode_length=300, **body)
    noisy = run_script(2, "square", episodes=2, seed=0, episode_length=300, action_noise_std=0.37, **body)
    assert quiet.rate("contact") == 1.0
    assert noisy.rate("contact") == 0.0


def test_action_noise_refused_when_negative(capsys):
    from teamhoi.cli import main

    with pytest.raises(SystemExit) as e:
        main(["bench", "mover-script", "--action-noise", "0,-0.1"])
    assert "--action-noise must be numbers >= 0" in str(e.value)
