from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar

from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from google.protobuf.internal import containers as _containers

from services.common.proto_gen.teamhoi.v1 import tensor_pb2 as _tensor_pb2

DESCRIPTOR: _descriptor.FileDescriptor

class ChunkId(_message.Message):
    __slots__ = ("actor_id", "env_group", "policy_version", "sequence", "incarnation")
    ACTOR_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_GROUP_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    actor_id: str
    env_group: str
    policy_version: int
    sequence: int
    incarnation: int
    def __init__(
        self,
        actor_id: str | None = ...,
        env_group: str | None = ...,
        policy_version: int | None = ...,
        sequence: int | None = ...,
        incarnation: int | None = ...,
    ) -> None: ...

class TrajectoryChunk(_message.Message):
    __slots__ = (
        "id",
        "team_size",
        "table",
        "policy_version",
        "discriminator_version",
        "horizon",
        "num_envs",
        "obs_proprio",
        "obs_object",
        "obs_goal",
        "obs_teammates",
        "actions",
        "log_probs",
        "values",
        "task_rewards",
        "style_rewards",
        "rewards",
        "dones",
        "bootstrap_values",
        "amp_windows",
        "np_dist_windows",
        "table_pose",
        "agent_roots",
        "hand_vectors",
        "rim_roll",
        "rollout_metrics",
    )
    class RolloutMetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: str | None = ..., value: float | None = ...) -> None: ...

    ID_FIELD_NUMBER: _ClassVar[int]
    TEAM_SIZE_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    DISCRIMINATOR_VERSION_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    OBS_PROPRIO_FIELD_NUMBER: _ClassVar[int]
    OBS_OBJECT_FIELD_NUMBER: _ClassVar[int]
    OBS_GOAL_FIELD_NUMBER: _ClassVar[int]
    OBS_TEAMMATES_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    LOG_PROBS_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    TASK_REWARDS_FIELD_NUMBER: _ClassVar[int]
    STYLE_REWARDS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    DONES_FIELD_NUMBER: _ClassVar[int]
    BOOTSTRAP_VALUES_FIELD_NUMBER: _ClassVar[int]
    AMP_WINDOWS_FIELD_NUMBER: _ClassVar[int]
    NP_DIST_WINDOWS_FIELD_NUMBER: _ClassVar[int]
    TABLE_POSE_FIELD_NUMBER: _ClassVar[int]
    AGENT_ROOTS_FIELD_NUMBER: _ClassVar[int]
    HAND_VECTORS_FIELD_NUMBER: _ClassVar[int]
    RIM_ROLL_FIELD_NUMBER: _ClassVar[int]
    ROLLOUT_METRICS_FIELD_NUMBER: _ClassVar[int]
    id: ChunkId
    team_size: int
    table: str
    policy_version: int
    discriminator_version: int
    horizon: int
    num_envs: int
    obs_proprio: _tensor_pb2.Tensor
    obs_object: _tensor_pb2.Tensor
    obs_goal: _tensor_pb2.Tensor
    obs_teammates: _tensor_pb2.Tensor
    actions: _tensor_pb2.Tensor
    log_probs: _tensor_pb2.Tensor
    values: _tensor_pb2.Tensor
    task_rewards: _tensor_pb2.Tensor
    style_rewards: _tensor_pb2.Tensor
    rewards: _tensor_pb2.Tensor
    dones: _tensor_pb2.Tensor
    bootstrap_values: _tensor_pb2.Tensor
    amp_windows: _tensor_pb2.Tensor
    np_dist_windows: _tensor_pb2.Tensor
    table_pose: _tensor_pb2.Tensor
    agent_roots: _tensor_pb2.Tensor
    hand_vectors: _tensor_pb2.Tensor
    rim_roll: _tensor_pb2.Tensor
    rollout_metrics: _containers.ScalarMap[str, float]
    def __init__(
        self,
        id: ChunkId | _Mapping | None = ...,
        team_size: int | None = ...,
        table: str | None = ...,
        policy_version: int | None = ...,
        discriminator_version: int | None = ...,
        horizon: int | None = ...,
        num_envs: int | None = ...,
        obs_proprio: _tensor_pb2.Tensor | _Mapping | None = ...,
        obs_object: _tensor_pb2.Tensor | _Mapping | None = ...,
        obs_goal: _tensor_pb2.Tensor | _Mapping | None = ...,
        obs_teammates: _tensor_pb2.Tensor | _Mapping | None = ...,
        actions: _tensor_pb2.Tensor | _Mapping | None = ...,
        log_probs: _tensor_pb2.Tensor | _Mapping | None = ...,
        values: _tensor_pb2.Tensor | _Mapping | None = ...,
        task_rewards: _tensor_pb2.Tensor | _Mapping | None = ...,
        style_rewards: _tensor_pb2.Tensor | _Mapping | None = ...,
        rewards: _tensor_pb2.Tensor | _Mapping | None = ...,
        dones: _tensor_pb2.Tensor | _Mapping | None = ...,
        bootstrap_values: _tensor_pb2.Tensor | _Mapping | None = ...,
        amp_windows: _tensor_pb2.Tensor | _Mapping | None = ...,
        np_dist_windows: _tensor_pb2.Tensor | _Mapping | None = ...,
        table_pose: _tensor_pb2.Tensor | _Mapping | None = ...,
        agent_roots: _tensor_pb2.Tensor | _Mapping | None = ...,
        hand_vectors: _tensor_pb2.Tensor | _Mapping | None = ...,
        rim_roll: _tensor_pb2.Tensor | _Mapping | None = ...,
        rollout_metrics: _Mapping[str, float] | None = ...,
    ) -> None: ...

class AmpWindowBatch(_message.Message):
    __slots__ = (
        "id",
        "team_size",
        "discriminator_version",
        "dones",
        "amp_frames",
        "amp_history",
        "amp_reset_frames",
        "np_dist_frames",
        "np_dist_history",
        "np_dist_reset",
    )
    ID_FIELD_NUMBER: _ClassVar[int]
    TEAM_SIZE_FIELD_NUMBER: _ClassVar[int]
    DISCRIMINATOR_VERSION_FIELD_NUMBER: _ClassVar[int]
    DONES_FIELD_NUMBER: _ClassVar[int]
    AMP_FRAMES_FIELD_NUMBER: _ClassVar[int]
    AMP_HISTORY_FIELD_NUMBER: _ClassVar[int]
    AMP_RESET_FRAMES_FIELD_NUMBER: _ClassVar[int]
    NP_DIST_FRAMES_FIELD_NUMBER: _ClassVar[int]
    NP_DIST_HISTORY_FIELD_NUMBER: _ClassVar[int]
    NP_DIST_RESET_FIELD_NUMBER: _ClassVar[int]
    id: ChunkId
    team_size: int
    discriminator_version: int
    dones: _tensor_pb2.Tensor
    amp_frames: _tensor_pb2.Tensor
    amp_history: _tensor_pb2.Tensor
    amp_reset_frames: _tensor_pb2.Tensor
    np_dist_frames: _tensor_pb2.Tensor
    np_dist_history: _tensor_pb2.Tensor
    np_dist_reset: _tensor_pb2.Tensor
    def __init__(
        self,
        id: ChunkId | _Mapping | None = ...,
        team_size: int | None = ...,
        discriminator_version: int | None = ...,
        dones: _tensor_pb2.Tensor | _Mapping | None = ...,
        amp_frames: _tensor_pb2.Tensor | _Mapping | None = ...,
        amp_history: _tensor_pb2.Tensor | _Mapping | None = ...,
        amp_reset_frames: _tensor_pb2.Tensor | _Mapping | None = ...,
        np_dist_frames: _tensor_pb2.Tensor | _Mapping | None = ...,
        np_dist_history: _tensor_pb2.Tensor | _Mapping | None = ...,
        np_dist_reset: _tensor_pb2.Tensor | _Mapping | None = ...,
    ) -> None: ...
