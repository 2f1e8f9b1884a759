"""The method's constants that more than one layer needs (docs/method.md): curriculum stages,
agent bodies, observation widths, goal multipliers, episode lengths.

A leaf module: it imports nothing from the package, so every layer (sim, task, nn, rl,
config, evaluation, commands) reads these names from here instead of keeping a copy.
Constants that only one module uses stay in that module.
"""

from __future__ import annotations

# Curriculum stages (spec 9), in training order.
STAGES: tuple[str, ...] = ("stage1", "stage2", "finetune")

# Agent bodies: the names of the registry teamhoi.sim.bodies.BODIES (which checks that it
# registers exactly these). "humanoid" is the product (spec 1); "mover" the point-mass test body.
BODY_KINDS: tuple[str, ...] = ("humanoid", "mover")

# The ten task-reward terms' weights of spec 5 ("Total"), in the spec's order: the fields of
# teamhoi.task.rewards.RewardWeights and the names `envs.reward_weights` accepts.
REWARD_TERMS: tuple[str, ...] = ("pos", "vel", "face_ang", "form", "hand", "contact", "lift", "transport", "align",
                                 "putdown")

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
TEAMMATE_DIM = 9  # angle about the centre (1) + relative root xy (2) + relative heading 6D (6)
# The observation parts a network may normalise (teamhoi.nn.normalizers, network.obs_norm_parts).
OBS_PARTS: tuple[str, ...] = ("proprio", "object", "goal", "teammates")

# Cameras of the video renderer (teamhoi.evaluation.video): the choices of every command that
# renders (eval --camera, motions play --camera, play --camera).
VIDEO_CAMERAS = ("follow", "team", "top", "fixed")
