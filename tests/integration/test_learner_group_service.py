"""Learner groups in the local service mode (issue 27): with learner.replicas = 2 and
amp.replicas = 2 the services' learners are rank 0 of two groups of local follower
processes, and the first update equals the single-process trainer's (same seed, max_policy_lag
0), as the one-process service's does (test_service_train)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_service_train import ray_session, redis_url, service_run, tiny_cfg  # noqa: F401  (fixtures)

pytestmark = pytest.mark.integration


def test_first_iteration_with_two_replicas_matches_single_process(ray_session, redis_url, tmp_path):  # noqa: F811
    from teamhoi.train.single_process import SingleProcessTrainer

    cfg = tiny_cfg(tmp_path / "svc", [1, 2], iterations=1, seed=3, **{"learner.replicas": 2, "amp.replicas": 2})
    run = service_run(cfg, redis_url, [[1, 2]], "group")
    try:
        run.start()
        assert [g.kind for g in run.groups] == ["ppo", "disc"]
        procs = [p for g in run.groups for p in g.procs]
        assert len(procs) == 2 and all(p.is_alive() for p in procs)
        run.run_until(1, timeout_s=240)
    finally:
        run.stop()
    assert not any(p.is_alive() for p in procs)  # the followers exit with the run
    service = run.records[0].metrics

    trainer = SingleProcessTrainer(tiny_cfg(tmp_path / "sp", [1, 2], iterations=1, seed=3))
    single = trainer.iteration()
    skip = ("update_seconds", "samples_per_s", "sample_passes_per_s")
    keys = [k for k in service if k.startswith(("ppo/", "loss/ppo", "amp/")) and not k.endswith(skip)]
    for required in ("ppo/advantage_std_before/n2", "ppo/samples", "ppo/grad_norm", "loss/ppo_value_loss"):
        assert required in keys and required in single, required
    for k in keys:
        if k in single:
            np.testing.assert_allclose(service[k], single[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # After the update both groups' rank 0 holds the one-process learners' weights. The
    # attention key biases are the exception: softmax ignores a shift shared by all keys,
    # so their gradient is rounding noise, which Adam turns into steps of about the
    # learning rate of either sign; they agree within 2 x lr x steps.
    for group_learner, one in ((run.learner.ppo.learner, trainer.learner), (run.disc.disc.learner, trainer.disc)):
        ref = one.model.state_dict()
        opt = getattr(one, "optimizer", None)
        noise = 0.0 if opt is None else 2.0 * opt.param_groups[0]["lr"] * max(
            float(st["step"]) for st in opt.state.values())
        for k, v in group_learner.model.state_dict().items():
            tol = max(1e-5, noise) if k.endswith("attn.k.bias") else 1e-5
            assert torch.allclose(v.double(), ref[k].double(), atol=tol, rtol=0), \
                f"{k} differs by {float((v.double() - ref[k].double()).abs().max())}"
    assert run.disc.disc.discriminator_version == 1
