from collections.abc import Iterable as _Iterable
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar

from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper

DESCRIPTOR: _descriptor.FileDescriptor

class SubmitOutcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SUBMIT_OUTCOME_UNSPECIFIED: _ClassVar[SubmitOutcome]
    SUBMIT_ACCEPTED: _ClassVar[SubmitOutcome]
    SUBMIT_DUPLICATE: _ClassVar[SubmitOutcome]
    SUBMIT_STALE: _ClassVar[SubmitOutcome]

SUBMIT_OUTCOME_UNSPECIFIED: SubmitOutcome
SUBMIT_ACCEPTED: SubmitOutcome
SUBMIT_DUPLICATE: SubmitOutcome
SUBMIT_STALE: SubmitOutcome

class WeightAnnouncement(_message.Message):
    __slots__ = ("name", "version", "step", "sha256", "size_bytes")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    SIZE_BYTES_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: int
    step: int
    sha256: str
    size_bytes: int
    def __init__(
        self,
        name: str | None = ...,
        version: int | None = ...,
        step: int | None = ...,
        sha256: str | None = ...,
        size_bytes: int | None = ...,
    ) -> None: ...

class EnvGroupSpec(_message.Message):
    __slots__ = ("env_group", "team_size", "num_envs", "table")
    ENV_GROUP_FIELD_NUMBER: _ClassVar[int]
    TEAM_SIZE_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    env_group: str
    team_size: int
    num_envs: int
    table: str
    def __init__(
        self,
        env_group: str | None = ...,
        team_size: int | None = ...,
        num_envs: int | None = ...,
        table: str | None = ...,
    ) -> None: ...

class RegisterRequest(_message.Message):
    __slots__ = ("actor_id", "incarnation", "groups")
    ACTOR_ID_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    GROUPS_FIELD_NUMBER: _ClassVar[int]
    actor_id: str
    incarnation: int
    groups: _containers.RepeatedCompositeFieldContainer[EnvGroupSpec]
    def __init__(
        self,
        actor_id: str | None = ...,
        incarnation: int | None = ...,
        groups: _Iterable[EnvGroupSpec | _Mapping] | None = ...,
    ) -> None: ...

class RegisterReply(_message.Message):
    __slots__ = ("policy_version", "discriminator_version", "max_policy_lag")
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    DISCRIMINATOR_VERSION_FIELD_NUMBER: _ClassVar[int]
    MAX_POLICY_LAG_FIELD_NUMBER: _ClassVar[int]
    policy_version: int
    discriminator_version: int
    max_policy_lag: int
    def __init__(
        self,
        policy_version: int | None = ...,
        discriminator_version: int | None = ...,
        max_policy_lag: int | None = ...,
    ) -> None: ...

class SubmitReply(_message.Message):
    __slots__ = ("outcome", "current_version")
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    CURRENT_VERSION_FIELD_NUMBER: _ClassVar[int]
    outcome: SubmitOutcome
    current_version: int
    def __init__(self, outcome: SubmitOutcome | str | None = ..., current_version: int | None = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ("history_from", "include_groups")
    HISTORY_FROM_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_GROUPS_FIELD_NUMBER: _ClassVar[int]
    history_from: int
    include_groups: bool
    def __init__(self, history_from: int | None = ..., include_groups: bool | None = ...) -> None: ...

class ServiceStatus(_message.Message):
    __slots__ = (
        "service",
        "version",
        "updates",
        "chunks_accepted",
        "chunks_duplicate",
        "chunks_stale",
        "chunks_invalid",
        "samples",
        "registered_actors",
        "buffered_chunks",
        "metrics_port",
        "stats_json",
        "actors_timed_out",
        "history_json",
        "healthy",
        "error",
        "published",
        "registered_groups",
    )
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_STALE_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_INVALID_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    REGISTERED_ACTORS_FIELD_NUMBER: _ClassVar[int]
    BUFFERED_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    METRICS_PORT_FIELD_NUMBER: _ClassVar[int]
    STATS_JSON_FIELD_NUMBER: _ClassVar[int]
    ACTORS_TIMED_OUT_FIELD_NUMBER: _ClassVar[int]
    HISTORY_JSON_FIELD_NUMBER: _ClassVar[int]
    HEALTHY_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    REGISTERED_GROUPS_FIELD_NUMBER: _ClassVar[int]
    service: str
    version: int
    updates: int
    chunks_accepted: int
    chunks_duplicate: int
    chunks_stale: int
    chunks_invalid: int
    samples: int
    registered_actors: int
    buffered_chunks: int
    metrics_port: int
    stats_json: str
    actors_timed_out: int
    history_json: _containers.RepeatedScalarFieldContainer[str]
    healthy: bool
    error: str
    published: WeightAnnouncement
    registered_groups: _containers.RepeatedScalarFieldContainer[str]
    def __init__(
        self,
        service: str | None = ...,
        version: int | None = ...,
        updates: int | None = ...,
        chunks_accepted: int | None = ...,
        chunks_duplicate: int | None = ...,
        chunks_stale: int | None = ...,
        chunks_invalid: int | None = ...,
        samples: int | None = ...,
        registered_actors: int | None = ...,
        buffered_chunks: int | None = ...,
        metrics_port: int | None = ...,
        stats_json: str | None = ...,
        actors_timed_out: int | None = ...,
        history_json: _Iterable[str] | None = ...,
        healthy: bool | None = ...,
        error: str | None = ...,
        published: WeightAnnouncement | _Mapping | None = ...,
        registered_groups: _Iterable[str] | None = ...,
    ) -> None: ...
