"""The settings of a learner group (issue 27; docs/services.md "Learner group"), declared
once: the PPO learner's section (`learner`, teamhoi.config.LearnerGroupConfig) and the
discriminator's (`amp`, teamhoi.rl.amp_config.AMPConfig) both inherit them, so the option is
the same for either learner. Validation of the address form is teamhoi.config's
(`group_address_problem`), which checks both sections. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass

from teamhoi.schema import config_field as _f


@dataclass
class ReplicaGroupConfig:
    """K replica processes of one learner that share each update and apply the same step."""

    replicas: int = _f(
        1,
        min=1,
        max=1024,
        help="learner group: K replica processes share each update's data (chunks for the PPO "
        "learner, windows for the discriminator) and all-reduce gradients, the per-team-size "
        "advantage statistics and normaliser moments (the update equals one learner's; "
        "docs/services.md 'Learner group'); service modes only (--local, --cluster); "
        "1 = one process",
    )
    group_address: str | None = _f(
        None,
        help="learner group on several nodes: HOST:PORT its rendezvous listens "
        "on (a name or address the followers reach); the service then "
        "waits for replicas - 1 followers started with `python -m "
        "services.learner --follow HOST:PORT` (services.discriminator for "
        "the amp section) instead of spawning local ones; null = local "
        "follower processes",
    )
    group_timeout_s: float = _f(
        300.0,
        min=1.0,
        max=86400.0,
        help="learner group: seconds any replica waits in one message or collective for "
        "the others (a dead or hung replica ends the update with an error naming it; "
        "joining is bounded by $TEAMHOI_GROUP_JOIN_TIMEOUT_S)",
    )
