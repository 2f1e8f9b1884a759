"""Mirror symmetry (teamhoi.nn.mirror): the maps match a reflected MuJoCo scene, and the
symmetric actor-critic is exactly equivariant / invariant."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from teamhoi.config import ConfigError, load_config
from teamhoi.constants import BODIES
from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, flatten_agent_obs
from teamhoi.nn.mirror import (
    GOAL_MIRROR,
    TEAMMATE_MIRROR,
    ObservationMirror,
    SignedPermutation,
    body_maps,
    object_mirror,
)
from teamhoi.rl.rollout import network_config
from teamhoi.sim.mover import MOVER_PHYSICS
from teamhoi.sim.tables import load_table
from teamhoi.task import geometry as geo
from teamhoi.task import observations as obs_mod

MOVER_PROPRIO_MIRROR, MOVER_ACTION_MIRROR = body_maps("mover")  # the registry's map (BODIES["mover"].mirror)


def _apply(m, x):
    perm, sign = m
    return x[..., perm] * sign


@pytest.mark.parametrize(
    "m",
    [object_mirror(), GOAL_MIRROR, TEAMMATE_MIRROR, MOVER_PROPRIO_MIRROR, MOVER_ACTION_MIRROR],
    ids=["object", "goal", "teammates", "proprio", "action"],
)
def test_every_map_is_an_involution(m):
    x = np.random.default_rng(0).normal(size=(5, len(m[0])))
    np.testing.assert_array_equal(_apply(m, _apply(m, x)), x)
    assert not np.array_equal(_apply(m, x), x)


def _observe(b, raw, table, target):
    kin, tab = b.kinematics(raw), b.table_state(raw)
    spec = load_table(table)
    pts, nrm, _ = geo.perimeter_points(spec.kind, spec.size)
    rim, _ = geo.perimeter_to_world(pts[None], nrm[None], geo.as_f64(tab.pos), geo.as_f64(tab.quat))
    t = obs_mod.task_obs(tab.pos, rim, kin.root_pos, kin.root_quat, kin.hand_pos, target, np.array([False]))
    return kin.proprio[0], t.object[0], t.goal[0], obs_mod.drop_self(t.teammates)[0]


@pytest.mark.parametrize(
    "table, atol, hand_atol", [("square", 2e-3, 2e-3), ("round", 2e-3, 2e-3), ("rectangle", 2.5e-2, 0.11)]
)
def test_maps_equal_the_observations_of_the_reflected_scene(table, atol, hand_atol, mover_scene):
    """Movers walk into the table and push it; the scene reflected in the world x axis
    (through the table centre), driven by the mirrored actions, must observe exactly the
    mirrored observations. The rectangle's perimeter points are symmetric to 1 cm only, so
    its hand vectors (from the hand's NEAREST point) may land one 0.1 m spacing apart."""
    rng = np.random.default_rng(1)
    n = 3
    th = np.array([0.3, 2.2, 4.1])
    root_xy = 1.6 * np.stack([np.cos(th), np.sin(th)], -1)
    yaw = th + np.pi + np.array([0.2, -0.4, 0.1])
    flip = np.array([1.0, -1.0])
    scenes = [mover_scene(n, table, root_xy, yaw), mover_scene(n, table, root_xy * flip, -yaw)]
    target = np.array([[4.0, 3.0, 0.94]])
    amap = MOVER_ACTION_MIRROR
    for _step in range(40):
        a = rng.uniform(-1, 1, (1, n, 4))
        a[..., 0] = 0.6  # into the table: contacts and a pushed table are part of the check
        for (m, b, d, raw), act in zip(scenes, (a, _apply(amap, a))):
            b.apply_actions([d], act, raw)
            mujoco.mj_step(m, d, nstep=MOVER_PHYSICS.substeps)
            mujoco.mj_kinematics(m, d)
            raw.read([d])
    tq = scenes[0][1].layout.table_qpos
    assert np.linalg.norm(scenes[0][2].qpos[tq : tq + 2]) > 0.01, "the movers pushed the table"
    orig = _observe(scenes[0][1], scenes[0][3], table, target)
    mirr = _observe(scenes[1][1], scenes[1][3], table, target * np.array([1.0, -1.0, 1.0]))
    maps = (MOVER_PROPRIO_MIRROR, object_mirror(), GOAL_MIRROR, TEAMMATE_MIRROR)
    for name, mp, o, r in zip(("proprio", "object", "goal", "teammates"), maps, orig, mirr):
        got = _apply(mp, o)
        if name == "object":
            np.testing.assert_allclose(got[..., 195:], r[..., 195:], atol=hand_atol, err_msg="hand vectors")
            got, r = got[..., :195], r[..., :195]
        np.testing.assert_allclose(got, r, atol=atol, err_msg=name)


def _net(**kw):
    base = dict(
        proprio_dim=10,
        action_dim=4,
        token_dim=16,
        tokenizer_hidden=(16,),
        ffn_dim=16,
        num_layers=2,
        head_hidden=(16,),
        max_team_size=4,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    cfg = NetworkConfig(**{**base, **kw})
    torch.manual_seed(0)
    return ActorCritic(cfg)


def _inputs(b=6, mates=2):
    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return flatten_agent_obs(r(b, 10), r(b, 201), r(b, 3), r(b, mates, 9))


def _mirrored(inp):
    mir = ObservationMirror("mover", 10, 4)
    p, o, g, t = mir.observe(inp.proprio, inp.object, inp.goal, inp.teammates)
    return flatten_agent_obs(p, o, g, t)


def test_symmetric_actor_critic_is_equivariant():
    net = _net(mirror_symmetry=True)
    inp = _inputs()
    act = SignedPermutation(*MOVER_ACTION_MIRROR)
    with torch.no_grad():
        m, mm = net.actor_mean(inp), net.actor_mean(_mirrored(inp))
        v, vm = net.value(inp), net.value(_mirrored(inp))
    torch.testing.assert_close(mm, act(m), atol=1e-6, rtol=0)
    torch.testing.assert_close(vm, v, atol=1e-6, rtol=0)
    lp, _, mean = net.evaluate(inp, m)
    torch.testing.assert_close(mean, m)
    assert torch.isfinite(lp).all()


def test_plain_actor_critic_is_not_equivariant():
    net = _net()
    inp = _inputs()
    with torch.no_grad():
        m, mm = net.actor_mean(inp), net.actor_mean(_mirrored(inp))
    assert (mm - SignedPermutation(*MOVER_ACTION_MIRROR)(m)).abs().max() > 1e-3


def test_symmetric_policy_has_no_sideways_command_on_a_symmetric_input():
    """An input equal to its own mirror image (everything on the agent's axis, one teammate
    straight ahead) gets zero leftward velocity and yaw rate."""
    net = _net(mirror_symmetry=True)
    inp = _inputs(b=1, mates=1)
    inp = flatten_agent_obs(
        *(
            0.5 * (x + y)
            for x, y in zip(
                (inp.proprio, inp.object, inp.goal, inp.teammates),
                (lambda q: (q.proprio, q.object, q.goal, q.teammates))(_mirrored(inp)),
            )
        )
    )
    with torch.no_grad():
        m = net.actor_mean(inp)[0]
    assert abs(float(m[1])) < 1e-6 and abs(float(m[2])) < 1e-6
    assert abs(float(m[0])) > 1e-4


def test_mirror_symmetry_is_rejected_for_the_humanoid():
    with pytest.raises(ConfigError, match=r"^shaping.mirror_symmetry: true needs a body with a left/right map"):
        load_config("stage1", overrides=["shaping.mirror_symmetry=true"])
    with pytest.raises(ValueError, match="mirror_symmetry: mirror symmetry 'mover' needs proprio_dim"):
        NetworkConfig(proprio_dim=223, action_dim=28, mirror_symmetry=True)
    with pytest.raises(ValueError, match="network.mirror_symmetry: expected bool"):
        NetworkConfig(proprio_dim=10, action_dim=4, mirror_symmetry="mover")
    # A stored config names the mirror's body: only 'none' and 'mover' exist.
    with pytest.raises(ValueError, match="network.mirror_symmetry: 'humanoid' is not allowed; allowed values: 'none'"):
        NetworkConfig.from_dict({"proprio_dim": 10, "action_dim": 4, "mirror_symmetry": "humanoid"})


def test_mover_preset_uses_mirror_symmetry_and_checkpoints_stay_compatible():
    mover_dims = (BODIES["mover"].proprio_dim, BODIES["mover"].action_dim)
    # the run config's shaping.mirror_symmetry is the network's (NetworkConfig, stored with it)
    assert network_config(load_config("mover_formation"), *mover_dims).mirror_symmetry is True
    assert network_config(load_config("stage1"), 223, 28).mirror_symmetry is False
    off = load_config("mover_formation", overrides=["shaping.mirror_symmetry=false"])
    assert network_config(off, *mover_dims).mirror_symmetry is False
    plain, sym = _net(), _net(mirror_symmetry=True)
    assert set(plain.state_dict()) == set(sym.state_dict()), "the maps are not saved"
