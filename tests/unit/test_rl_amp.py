"""Discriminator learner (spec 6): loss by hand, replay rule, far-only D_full, resume."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from teamhoi.nn.discriminator import Discriminator
from teamhoi.rl.amp import DiscriminatorLearner, WindowBuffer, discriminator_loss
from teamhoi.rl.amp_config import AMPConfig

torch.set_num_threads(1)


def _relu(x):
    return np.maximum(x, 0.0)


def test_discriminator_loss_hand_computed():
    torch.manual_seed(0)
    disc = Discriminator(625, hidden=(3, 2)).double()
    cfg = AMPConfig()
    rng = np.random.default_rng(0)
    agent, demo = rng.normal(size=(4, 625)) * 0.3, rng.normal(size=(5, 625)) * 0.3
    terms = discriminator_loss(disc, torch.tensor(agent), torch.tensor(demo), cfg)

    W1, b1 = disc.trunk[0].weight.detach().numpy(), disc.trunk[0].bias.detach().numpy()
    W2, b2 = disc.trunk[2].weight.detach().numpy(), disc.trunk[2].bias.detach().numpy()
    w3, b3 = disc.logit.weight.detach().numpy()[0], float(disc.logit.bias.detach())
    std = np.sqrt(1.0 + 1e-5)  # fresh normaliser: mean 0, var 1, eps 1e-5

    def forward(x):
        xn = x / std
        h1 = W1 @ xn + b1
        h2 = W2 @ _relu(h1) + b2
        logit = w3 @ _relu(h2) + b3
        grad = W1.T @ ((h1 > 0) * (W2.T @ ((h2 > 0) * w3)))  # d logit / d xn
        return logit, grad

    la = np.array([forward(x)[0] for x in agent])
    ld, gd = zip(*(forward(x) for x in demo))
    ld = np.array(ld)
    logistic = 0.5 * (np.mean(np.log1p(np.exp(la))) + np.mean(np.log1p(np.exp(-ld))))
    gp = np.mean([np.sum(g**2) for g in gd])
    logit_reg = np.sum(w3**2)
    wd = np.sum(W1**2) + np.sum(W2**2) + np.sum(w3**2)
    total = 5.0 * (logistic + 5.0 * gp + 0.01 * logit_reg + 1e-4 * wd)
    np.testing.assert_allclose(float(terms.logistic.detach()), logistic, rtol=1e-10)
    np.testing.assert_allclose(float(terms.grad_penalty.detach()), gp, rtol=1e-10)
    np.testing.assert_allclose(float(terms.weight_decay.detach()), wd, rtol=1e-10)
    np.testing.assert_allclose(float(terms.total.detach()), total, rtol=1e-10)
    np.testing.assert_allclose(terms.agent_logits.numpy(), la, rtol=1e-10)


def test_replay_keep_probability():
    g = torch.Generator().manual_seed(0)
    buf = WindowBuffer(capacity=100, dim=2, keep_prob=0.01)
    assert buf.store(torch.zeros(100, 2), g) == 100  # everything is kept until the buffer is full
    kept = sum(buf.store(torch.ones(1000, 2), g) for _ in range(100))  # 100k offered
    assert 850 <= kept <= 1150  # binomial(100k, 0.01): mean 1000, sd 31.5
    assert len(buf) == 100 and buf.total_stored == 100 + kept
    big = WindowBuffer(capacity=10, dim=2, keep_prob=0.01)
    assert big.store(torch.arange(60.0).reshape(30, 2), g) == 10  # a batch larger than capacity is subsampled


def _demo(offset):
    return lambda count, rng: (rng.normal(size=(count, 625)) + offset).astype(np.float32)


def small_learner(seed=0, **kw):
    base = dict(
        hidden_sizes=(32, 16),
        minibatch_size=32,
        epochs=2,
        replay_size=200,
        demo_buffer_size=300,
        demo_refresh=16,
        learning_rate=1e-3,
        seed=seed,
        schedule="epochs",
        max_grad_norm=1.0,
        full_min_samples=0,
        logit_init_scale=None,
    )
    base.update(kw)
    return DiscriminatorLearner(AMPConfig(**base), _demo(1.0), _demo(-1.0))


def test_full_discriminator_trains_only_on_far_windows():
    torch.manual_seed(0)
    learner = small_learner()
    rng = np.random.default_rng(1)
    windows = rng.normal(size=(100, 625)).astype(np.float32)
    np_dist = np.full((100, 5), 3.0, np.float32)
    np_dist[:70, 2] = 0.5  # 70 windows have a near frame
    far = (np_dist > 1.0).all(-1)
    before = {k: v.clone() for k, v in learner.model.full.state_dict().items()}
    stats = learner.update(windows, far)
    assert stats.samples_full == 30 and stats.samples_masked == 100
    assert stats.replay_size_full == 30 and stats.replay_size_masked == 100
    assert stats.steps_full == 2 * 1 and stats.steps_masked == 2 * 4
    assert float(learner.model.full.normalizer.count) == 60  # 30 agent + 30 demo windows
    assert learner.discriminator_version == 1
    # no far window: D_full is left unchanged
    snap = {k: v.clone() for k, v in learner.model.full.state_dict().items()}
    stats2 = learner.update(windows, np.zeros(100, bool))
    assert stats2.steps_full == 0 and np.isnan(stats2.loss_full)
    for k, v in learner.model.full.state_dict().items():
        assert torch.equal(v, snap[k]), k
    assert any(not torch.equal(v, before[k]) for k, v in snap.items())


def test_discriminators_learn_to_separate():
    torch.manual_seed(0)
    learner = small_learner(epochs=4)
    rng = np.random.default_rng(2)
    for _ in range(5):
        stats = learner.update(rng.normal(size=(128, 625)).astype(np.float32) - 1.0, np.ones(128, bool))
    assert stats.agent_accuracy_full > 0.9 and stats.demo_accuracy_full > 0.9


def test_state_dict_round_trip_is_bit_exact():
    torch.manual_seed(0)
    a = small_learner(seed=4)
    rng = np.random.default_rng(3)
    w1, w2 = (rng.normal(size=(64, 625)).astype(np.float32) for _ in range(2))
    f1, f2 = rng.random(64) < 0.5, rng.random(64) < 0.5
    a.update(w1, f1)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    sa = a.update(w2, f2)
    torch.manual_seed(99)
    b = small_learner(seed=5)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=False))
    sb = b.update(w2, f2)
    assert sa.loss_masked == sb.loss_masked and b.discriminator_version == 2
    for (k, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(x, y), k


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="replay_keep_prob"):
        AMPConfig(replay_keep_prob=2.0)
    learner = small_learner()
    with pytest.raises(ValueError, match="far flags"):
        learner.update(np.zeros((4, 625), np.float32), np.zeros(3, bool))


def test_config_from_run_config_section():
    """The run config's amp section IS the learner's AMPConfig (one schema); from_config adds the
    PPO minibatching of the ppo section and the run-level settings, and refuses anything else."""
    from teamhoi.config import TrainConfig, load_config

    run = load_config("smoke", overrides=["ppo.epochs=3", "ppo.minibatch_unit=agent_samples", "train.seed=4"])
    assert isinstance(run.amp, AMPConfig) and TrainConfig.__dataclass_fields__["amp"].type in ("AMPConfig", AMPConfig)
    cfg = AMPConfig.from_config(run.amp, ppo=run.ppo, device="cpu", seed=run.seed)
    assert (cfg.ppo_epochs, cfg.ppo_minibatch_size, cfg.ppo_minibatch_unit) == (3, 16, "agent_samples")
    assert (cfg.device, cfg.seed, run.amp.seed) == ("cpu", 4, 4)  # seed: run-level, synced from train.seed
    for name in (
        "learning_rate",
        "loss_weight",
        "gradient_penalty",
        "logit_reg",
        "weight_decay",
        "minibatch_size",
        "replay_size",
        "replay_keep_prob",
        "demo_buffer_size",
        "demo_refresh",
        "style_reward_scale",
        "hidden_sizes",
        "full_min_samples",
        "schedule",
        "max_grad_norm",
        "logit_init_scale",
    ):
        assert getattr(cfg, name) == getattr(run.amp, name), name
    keys = run.to_dict()["amp"]
    assert not {"ppo_epochs", "ppo_minibatch_size", "ppo_minibatch_unit", "device", "seed"} & set(keys)
    with pytest.raises(ValueError, match="not run-level or derived"):
        AMPConfig.from_config(run.amp, ppo=run.ppo, learning_rate=1e-3)
    with pytest.raises(TypeError, match="expected a section of type AMPConfig, got PPOConfig"):
        AMPConfig.from_config(run.ppo, ppo=run.ppo)


def test_replay_keep_mask_then_kept_store_equals_storing_the_offer():
    """A learner group gathers only the windows the replay keeps (issue 36): drawing the keep mask
    first and storing the kept windows leaves the buffer (data, flags, head, size) and the
    generator exactly as storing the whole offer does."""
    from teamhoi.rl.amp import WindowBuffer

    rng = np.random.default_rng(3)
    a, b = WindowBuffer(40, 4, keep_prob=0.3), WindowBuffer(40, 4, keep_prob=0.3)
    ga, gb = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for _ in range(6):  # fills the buffer, then the keep rule applies
        sizes = torch.as_tensor(rng.integers(1, 4, size=7), dtype=torch.int64)
        x = torch.as_tensor(rng.standard_normal((int(sizes.sum()), 4)), dtype=torch.float32)
        far = torch.as_tensor(rng.random(int(sizes.sum())) < 0.5)
        a.store(x, ga, row_sizes=sizes, flags=far)
        keep = b.keep_mask(int(x.shape[0]), gb, sizes)
        if keep is None:
            b.store(x, gb, flags=far, kept=True)
        else:
            b.store(x[keep], gb, flags=far[keep], kept=True)
    assert a.total_stored > a.capacity  # the keep path ran
    assert torch.equal(a.data, b.data) and torch.equal(a.flags, b.flags)
    assert (a.head, a.size, a.total_stored) == (b.head, b.size, b.total_stored)
    assert torch.equal(ga.get_state(), gb.get_state())


def test_background_checkpoint_holds_the_state_at_submit_and_resumes_bit_exact(tmp_path):
    """The discriminator service's checkpoints leave the update loop as a snapshot written on
    a background thread (issue 36): the file is the state when it was submitted even though
    the learner updates on at once, and a learner resumed from it continues bit-exact."""
    from teamhoi.train.checkpoint import CheckpointWriter, checkpoint_state, list_checkpoints, load_checkpoint

    torch.manual_seed(0)
    a = small_learner(seed=4, schedule="per_ppo_minibatch", ppo_minibatch_size=16, ppo_epochs=2)
    rng = np.random.default_rng(3)
    w = [rng.normal(size=(64, 625)).astype(np.float32) for _ in range(2)]
    f = [rng.random(64) < 0.5 for _ in range(2)]
    a.update(w[0], f[0])
    writer = CheckpointWriter("disc")
    folder = tmp_path / "discriminator"
    writer.submit(
        folder,
        1,
        checkpoint_state("discriminator", {}, {"updates": 1}, {"discriminators": a.state_dict()}),
        kind="discriminator",
    )
    sa = a.update(w[1], f[1])  # in place, while the writer may still be saving
    assert writer.flush(timeout_s=120) and writer.written == 1 and writer.idle
    b = small_learner(seed=5, schedule="per_ppo_minibatch", ppo_minibatch_size=16, ppo_epochs=2)
    b.load_state_dict(load_checkpoint(list_checkpoints(folder)[-1][1])["discriminators"])
    sb = b.update(w[1], f[1])
    assert sa.loss_masked == sb.loss_masked and b.discriminator_version == 2
    for (k, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(x, y), k
    assert torch.equal(a.replay.data[: len(a.replay)], b.replay.data[: len(b.replay)])


def test_background_checkpoints_stay_bounded_and_report_failures(tmp_path):
    """Submits faster than the disk: at most one write runs and one waits (the newest
    replaces a waiting one), `keep` files stay; a failed write is raised naming its iteration."""
    from teamhoi.train.checkpoint import CheckpointWriter, checkpoint_state, list_checkpoints

    writer = CheckpointWriter("disc")
    state = checkpoint_state("discriminator", {}, {"updates": 0}, {"discriminators": {"x": torch.zeros(1 << 20)}})
    for it in range(1, 41):
        writer.submit(tmp_path / "discriminator", it, state, keep=2, kind="discriminator")
    assert writer.flush(timeout_s=120)
    assert writer.written + writer.superseded == 40 and writer.written >= 1
    ckpts = list_checkpoints(tmp_path / "discriminator")
    assert len(ckpts) <= 2 and ckpts[-1][0] == 40  # the newest always written
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    writer.submit(blocker / "discriminator", 41, state, kind="discriminator")
    with pytest.raises(RuntimeError, match="checkpoint of iteration 41 failed"):
        writer.flush(timeout_s=120)
    writer.submit(tmp_path / "discriminator", 42, state, keep=2, kind="discriminator")  # the error was reported once
    assert writer.flush(timeout_s=120) and list_checkpoints(tmp_path / "discriminator")[-1][0] == 42


def test_buffer_segments_written_once_and_resume_bit_exact(tmp_path):
    """The discriminator service's buffers as segment files (issue 36): after the first
    checkpoint each one writes only the segments its update changed, the segment folder holds
    what the kept checkpoints name (flat over many checkpoints), and a learner loaded from
    the newest (`load_checkpoint` puts the buffers back) continues bit-exact."""
    from teamhoi.rl.amp import BUFFERS
    from teamhoi.train.buffer_segments import SEGMENTS_DIR, BufferSegments
    from teamhoi.train.checkpoint import CheckpointWriter, checkpoint_state, list_checkpoints, load_checkpoint

    kw = dict(replay_size=400, demo_buffer_size=320, demo_refresh=16, replay_keep_prob=0.05)
    torch.manual_seed(0)
    a = small_learner(seed=4, **kw)
    rng = np.random.default_rng(3)
    segments, writer, folder = BufferSegments(segment_rows=16), CheckpointWriter("disc"), tmp_path / "discriminator"
    copied, files_seen, held = [], [], []
    for it in range(1, 31):
        a.update(rng.normal(size=(48, 625)).astype(np.float32), rng.random(48) < 0.5)
        parts = {"discriminators": a.state_dict(include_buffers=False)}
        entries, files = segments.snapshot({n: getattr(a, n) for n in BUFFERS}, it)
        parts["discriminators"].pop("buffers")
        parts["discriminators"].update(entries)
        state = checkpoint_state("discriminator", {}, {"updates": it}, parts)
        writer.submit(
            folder,
            it,
            state,
            keep=2,
            kind="discriminator",
            segment_files=files,
            written=lambda e=entries: segments.committed(e),
        )
        assert writer.flush(timeout_s=120)
        copied.append(sum(int(seg["data"].shape[0]) for seg in files.values()))
        files_seen.append(len(list((folder / SEGMENTS_DIR).iterdir())))
        held.append(sum(len(getattr(a, n)) for n in BUFFERS))
    assert copied[0] == held[0]  # the first checkpoint writes everything
    # Later ones: the demo refresh (16 rows into each demo buffer) and the replay's kept rows,
    # a few 16-row segments each, far below the buffers' rows.
    assert max(copied[-10:]) <= 8 * 16 < held[-1]
    total_segments = sum(-(-len(getattr(a, n)) // 16) for n in BUFFERS)
    assert max(files_seen[-10:]) <= 2 * total_segments  # what the two kept checkpoints name
    a_next = a.update(w := rng.normal(size=(48, 625)).astype(np.float32), f := rng.random(48) < 0.5)
    b = small_learner(seed=9, **kw)
    b.load_state_dict(load_checkpoint(list_checkpoints(folder)[-1][1])["discriminators"])
    b_next = b.update(w, f)
    assert a_next.loss_masked == b_next.loss_masked
    for n in BUFFERS:
        assert torch.equal(getattr(a, n).data, getattr(b, n).data), n
