"""The method's constants that more than one layer needs (docs/method.md): curriculum stages,
agent bodies, observation widths, goal multipliers, episode lengths.

A leaf module: it imports nothing from the package (only the standard library), so every
layer (sim, task, nn, rl, config, evaluation, commands) reads these names from here instead
of keeping a copy.
Constants that only one module uses stay in that module.
"""

from __future__ import annotations

from dataclasses import dataclass

# Curriculum stages (spec 9), in training order.
STAGES: tuple[str, ...] = ("stage1", "stage2", "finetune")


# The ten task-reward terms' weights of spec 5 ("Total"), in the spec's order: the fields of
# teamhoi.task.rewards.RewardWeights and the names `envs.reward_weights` accepts.
REWARD_TERMS: tuple[str, ...] = (
    "pos",
    "vel",
    "face_ang",
    "form",
    "hand",
    "contact",
    "lift",
    "transport",
    "align",
    "putdown",
)

# Largest team a scene is built for (the agent colours, tables and limits are sized for it).
MAX_TEAM_SIZE = 16

# Default control steps per episode of each stage (spec 3 / 9).
EPISODE_LENGTH: dict[str, int] = {"stage1": 400, "stage2": 600, "finetune": 600}

# Scale of the goal token per stage (spec 4.3 / 9): no goal in stage 1.
GOAL_MULTIPLIER: dict[str, float] = {"stage1": 0.0, "stage2": 1.0, "finetune": 1.0}


def goal_multiplier(stage: str) -> float:
    """The goal token's scale in `stage` (spec 4.3 / 9); ValueError naming the stages otherwise."""
    if stage not in GOAL_MULTIPLIER:
        raise ValueError(f"stage must be one of {list(STAGES)}, got {stage!r}")
    return GOAL_MULTIPLIER[stage]


# Observation widths (spec 4). The humanoid's proprioception: root height (1) + 14 non-root
# body positions (42) + 15 rotations as 6D (90) + 15 linear (45) and 15 angular (45)
# velocities; the mover's is its own (teamhoi.sim.mover.MOVER_PROPRIO_DIM).
HUMANOID_PROPRIO_DIM = 223
OBJECT_DIM = 201  # table centre (3) + 64 perimeter points (192) + nearest point -> hand vectors (6)
GOAL_DIM = 3  # target - table centre
# Spec 3: the table-centre goal's distance from the start, uniform in [3, 10] m. The upper end
# also bounds the goal observation (teamhoi.task.observation_bounds), so no setting may draw
# beyond it (`shaping.goal_distance_range`).
GOAL_DISTANCE_RANGE: tuple[float, float] = (3.0, 10.0)
TEAMMATE_DIM = 9  # angle about the centre (1) + relative root xy (2) + relative heading 6D (6)
# The observation parts a network may normalise (teamhoi.nn.normalizers, network.obs_norm_parts).
OBS_PARTS: tuple[str, ...] = ("proprio", "object", "goal", "teammates")


@dataclass(frozen=True)
class BodyMirror:
    """A body's left-right reflection (teamhoi.nn.mirror): out[..., i] = x[..., perm[i]] * sign[i]
    on its proprio values and on its actions."""

    proprio_perm: tuple[int, ...]
    proprio_sign: tuple[float, ...]
    action_perm: tuple[int, ...]
    action_sign: tuple[float, ...]


@dataclass(frozen=True)
class BodyKind:
    """What the layers above the simulation need to know of an agent body, without MuJoCo:
    every per-body decision (the config's checks, the AMP services, the evaluation's
    dimensions, the export's files) reads one of these attributes instead of the body's name.
    Its simulation (teamhoi.sim.body.AgentBody) is `teamhoi.sim.bodies.body_class(name)`,
    whose `kind` is this entry."""

    name: str  # EnvConfig.body
    action_dim: int  # actions per agent, in [-1, 1]
    proprio_dim: int  # P of AgentObs.proprio (spec 4.1 for the humanoid)
    has_amp: bool  # the AMP style prior applies (spec 6): AMP frames, discriminators and their service
    skeleton: bool  # the humanoid skeleton: one BVH per agent, dof/body arrays in scene.npz (motions export)
    mirror: BodyMirror | None  # its left/right map, where one exists (shaping.mirror_symmetry, teamhoi.nn.mirror)
    planar_actions: bool  # actions 0 and 1 are planar velocities (shaping.team_noise_frame 'table')
    help: str


# The mover's widths (teamhoi.sim.mover: velocity commands, heading-frame proprioception).
MOVER_ACTION_DIM = 4
MOVER_PROPRIO_DIM = 10
MOVER_MIRROR = BodyMirror(
    # proprio: v_fwd, v_left, yaw rate | left hand xyz | right hand xyz | hand slide rate; the
    # heading frame's y is negated and the hands swap
    proprio_perm=(0, 1, 2, 6, 7, 8, 3, 4, 5, 9),
    proprio_sign=(1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, 1.0),
    # action: forward, leftward, yaw rate, hand height
    action_perm=(0, 1, 2, 3),
    action_sign=(1.0, -1.0, -1.0, 1.0),
)

# Agent bodies, the one registry: "humanoid" is the product (spec 1); "mover" the point-mass
# test body. teamhoi.sim.bodies checks at import that every entry has exactly one simulation.
BODIES: dict[str, BodyKind] = {
    k.name: k
    for k in (
        BodyKind(
            "humanoid",
            action_dim=28,
            proprio_dim=HUMANOID_PROPRIO_DIM,
            has_amp=True,
            skeleton=True,
            mirror=None,  # the left/right bodies and joints' map is not implemented
            planar_actions=False,
            help="the AMP humanoid (spec 1): 28 PD targets, style reward",
        ),
        BodyKind(
            "mover",
            action_dim=MOVER_ACTION_DIM,
            proprio_dim=MOVER_PROPRIO_DIM,
            has_amp=False,
            skeleton=False,
            mirror=MOVER_MIRROR,
            planar_actions=True,
            help="fast point-mass test body without AMP: style reward 0",
        ),
    )
}
BODY_KINDS: tuple[str, ...] = tuple(BODIES)  # the names, for choices


def body_kind(name: str) -> BodyKind:
    """The registered body `name`; ValueError naming the allowed names otherwise."""
    if name not in BODIES:
        raise ValueError(f"body must be one of {BODY_KINDS}, got {name!r}")
    return BODIES[name]


# Cameras of the video renderer (teamhoi.evaluation.video): the choices of every command that
# renders (eval --camera, motions play --camera, play --camera).
VIDEO_CAMERAS = ("follow", "team", "top", "fixed")
