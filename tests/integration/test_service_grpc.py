"""The learner service for real: a redis-server on a free port, the gRPC server on loopback,
a real PPOLearner (tiny network). Malformed chunks are refused with INVALID_ARGUMENT naming
the field and counted; the service keeps serving, deduplicates, updates once every
registered group has sent its chunk, and publishes the new policy to Redis."""

from __future__ import annotations

import copy
import json
import time
import urllib.request
from dataclasses import replace

import grpc
import numpy as np
import pytest
import torch

from services.weights.weight_store import WeightStore
from services.wire.codec import ChunkMeta, chunk_to_proto, ndarray_to_tensor
from services.wire.grpc_util import LEARNER_SERVICE, channel_options, check_health
from services.wire.proto import service_pb2, service_pb2_grpc
from services.wire.settings import ServiceSettings
from teamhoi.constants import BODIES
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.ppo import PPOConfig

pytestmark = pytest.mark.integration


@pytest.fixture()
def learner(redis_url, tiny_learner, request):
    torch.set_num_threads(1)
    settings = replace(
        ServiceSettings(redis_url=redis_url),
        key_prefix=f"t-{request.node.name}",
        actor_timeout_s=getattr(request, "param", 120.0),
    )
    # the big chunk below: the services accept what the config produces
    svc = tiny_learner(settings, (1, 2, 3), ["envs.envs_per_group=400"])
    yield svc
    svc.stop()


P, A = BODIES["mover"].proprio_dim, BODIES["mover"].action_dim  # tiny_learner's network's widths


def make_chunk(T=4, E=3, n=2, seed=0, policy_version=0) -> RolloutChunk:
    """A well-formed chunk of random data (learner columns only)."""
    rng = np.random.default_rng(seed)

    def f(*shape):
        return rng.standard_normal(shape).astype(np.float32)

    def obs(*shape):  # inside every element's bound (6D rotations: |x| <= 1, teamhoi.task.observation_bounds)
        return rng.uniform(-0.9, 0.9, shape).astype(np.float32)

    return RolloutChunk(
        team_size=n,
        table="square",
        policy_version=policy_version,
        discriminator_version=0,
        obs_proprio=obs(T, E, n, P),
        obs_object=obs(T, E, n, 201),
        obs_goal=obs(T, E, n, 3),
        obs_teammates=obs(T, E, n, n - 1, 9),
        actions=f(T, E, n, A),
        log_probs=f(T, E, n),
        values=f(T, E, n),
        task_rewards=f(T, E, n),
        style_rewards=np.abs(f(T, E, n)),
        rewards=f(T, E, n),
        dones=rng.random((T, E)) < 0.3,
        bootstrap_values=f(E, n),
        amp_windows=None,
        np_dist_windows=None,
    )


def _stub(svc):
    ch = grpc.insecure_channel(svc.address, options=channel_options(svc.settings.max_message_bytes))
    return ch, service_pb2_grpc.LearnerStub(ch)


def _register(stub, actor="actor-0", groups=(("n1/square", 1), ("n2/square", 2))):
    req = service_pb2.RegisterRequest(actor_id=actor, incarnation=0)
    for name, n in groups:
        req.groups.add(env_group=name, team_size=n, num_envs=3, table="square")
    return stub.Register(req, timeout=5)


def _msg(n=2, group="n2/square", **kw):
    return chunk_to_proto(make_chunk(n=n, **kw), ChunkMeta("actor-0", group))


def _status_after(stub, updates: int, timeout_s: float = 30.0):
    """Status once the service reports `updates` (weights reach Redis just before that)."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        st = stub.Status(service_pb2.StatusRequest(history_from=0), timeout=5)
        if st.updates >= updates or time.monotonic() > deadline:
            return st
        time.sleep(0.02)


def _expect_invalid(stub, msg, field):
    with pytest.raises(grpc.RpcError) as e:
        stub.SubmitChunk(msg, timeout=10)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details().startswith(field + ":"), e.value.details()
    assert dict(e.value.trailing_metadata())["teamhoi-invalid-field"] == field


def test_health_and_initial_weights(learner):
    assert check_health(learner.address, LEARNER_SERVICE) == "SERVING"
    assert check_health(learner.address, "") == "SERVING"
    store = WeightStore(learner.settings.redis_url, "policy", prefix=learner.settings.key_prefix)
    header, state = store.fetch_state_dict()
    assert header.version == 0 and set(state) == set(learner.ppo.inference_state_dict())


def test_malformed_chunks_refused_counted_and_service_keeps_serving(learner):
    ch, stub = _stub(learner)
    with ch:
        # Not registered yet: FAILED_PRECONDITION, not counted as a chunk.
        with pytest.raises(grpc.RpcError) as e:
            stub.SubmitChunk(_msg(), timeout=10)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        _register(stub)

        m = _msg()
        ndarray_to_tensor(np.zeros((4, 3, 2), np.float64), m.rewards)
        _expect_invalid(stub, m, "rewards")  # wrong dtype
        m = _msg()
        ndarray_to_tensor(np.zeros((4, 3, 2, A + 2), np.float32), m.actions)
        _expect_invalid(stub, m, "actions")  # wrong shape
        m = _msg()
        r = np.zeros((4, 3, 2), np.float32)
        r[0, 0, 1] = np.nan
        ndarray_to_tensor(r, m.rewards)
        _expect_invalid(stub, m, "rewards")  # NaN reward
        m = _msg()
        m.episode_end_r_form.extend([0.5, 1.5])
        _expect_invalid(stub, m, "episode_end_r_form")  # r_form lies in [0, 1]
        m = _msg()
        m.episode_end_r_form.extend([0.5] * 129)
        _expect_invalid(stub, m, "episode_end_r_form")  # more than MAX_EPISODE_ENDS_PER_CHUNK
        # registration is checked before decoding: an unregistered group is refused first
        _expect_invalid(stub, chunk_to_proto(make_chunk(n=4), ChunkMeta("actor-0", "n4/square")), "id.env_group")
        _expect_invalid(stub, chunk_to_proto(make_chunk(n=3), ChunkMeta("actor-0", "n3/square")), "id.env_group")
        _expect_invalid(stub, chunk_to_proto(make_chunk(n=1), ChunkMeta("actor-0", "n2/square")), "team_size")

        st = stub.Status(service_pb2.StatusRequest(), timeout=5)
        assert (st.chunks_invalid, st.chunks_accepted, st.updates) == (8, 0, 0)
        text = urllib.request.urlopen(f"http://127.0.0.1:{st.metrics_port}/metrics", timeout=5).read().decode()
        assert 'teamhoi_learner_chunks_total{outcome="invalid"} 8.0' in text
        assert 'teamhoi_learner_invalid_chunks_total{field="rewards"} 2.0' in text
        assert check_health(learner.address, LEARNER_SERVICE) == "SERVING"

        # Valid chunks still go through: a large one (> gRPC's 4 MB default) and a duplicate.
        big = chunk_to_proto(make_chunk(n=2, T=8, E=400, seed=1), ChunkMeta("actor-0", "n2/square"))
        assert big.ByteSize() > 4 * 2**20
        assert stub.SubmitChunk(big, timeout=30).outcome == service_pb2.SUBMIT_ACCEPTED
        assert stub.SubmitChunk(big, timeout=30).outcome == service_pb2.SUBMIT_DUPLICATE
        small = chunk_to_proto(make_chunk(n=1, seed=2), ChunkMeta("actor-0", "n1/square"))
        assert stub.SubmitChunk(small, timeout=10).outcome == service_pb2.SUBMIT_ACCEPTED

        store = WeightStore(learner.settings.redis_url, "policy", prefix=learner.settings.key_prefix)
        assert store.wait_for_version(1, timeout_s=60) == 1
        header, state = store.fetch_state_dict(1)
        assert header.step == 1
        from teamhoi.nn.actor_critic import ActorCritic

        ActorCritic(learner.ppo.net_cfg).load_inference_state_dict(state)  # loadable by a sampler

        st = _status_after(stub, 1)
        assert (st.version, st.updates, st.chunks_accepted, st.chunks_duplicate, st.chunks_invalid) == (1, 1, 2, 1, 8)
        assert (st.published.name, st.published.version, st.published.sha256) == ("policy", 1, header.sha256)
        assert st.samples == 8 * 400 * 2 + 4 * 3 * 1
        stats = json.loads(st.stats_json)
        for n in (1, 2):  # spec 8: advantages normalised within each team size
            assert abs(stats[f"ppo/advantage_mean_after/n{n}"]) < 1e-5
            assert abs(stats[f"ppo/advantage_std_after/n{n}"] - 1.0) < 1e-3
        assert stats["ppo/samples_per_team_size/n1"] == 12

        # A chunk of the old version is now stale (max_policy_lag 0); one of a future version means
        # the learner went back (restarted from a checkpoint): the actor must register again.
        assert stub.SubmitChunk(small, timeout=10).outcome == service_pb2.SUBMIT_STALE
        with pytest.raises(grpc.RpcError) as e:
            stub.SubmitChunk(
                chunk_to_proto(replace(make_chunk(n=1), policy_version=5), ChunkMeta("actor-0", "n1/square")),
                timeout=10,
            )
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "Register again" in e.value.details()


@pytest.mark.parametrize("learner", [1.0], indirect=True)  # actor_timeout_s = 1 s
def test_dead_actor_does_not_stall_the_learner(learner):
    ch, stub = _stub(learner)
    with ch:
        _register(stub, "actor-0", (("n1/square", 1),))
        _register(stub, "actor-1", (("n2/square", 2),))
        stub.SubmitChunk(chunk_to_proto(make_chunk(n=1), ChunkMeta("actor-0", "n1/square")), timeout=10)
        stub.SubmitChunk(chunk_to_proto(make_chunk(n=2), ChunkMeta("actor-1", "n2/square")), timeout=10)
        _status_after(stub, 1)
        # round 1: actor-1, which delivered in round 0, "dies" without sending
        stub.SubmitChunk(
            chunk_to_proto(make_chunk(n=1, policy_version=1), ChunkMeta("actor-0", "n1/square")), timeout=10
        )
        store = WeightStore(learner.settings.redis_url, "policy", prefix=learner.settings.key_prefix)
        assert store.wait_for_version(2, timeout_s=30) == 2  # after the 1 s deadline, without actor-1
        st = _status_after(stub, 2)
        assert (st.updates, st.actors_timed_out, st.registered_actors) == (2, 1, 1)
        assert json.loads(st.history_json[1])["service/timed_out_actors"] == 1.0
        # the learning rate it used is logged (constant schedule here: the configured value)
        assert json.loads(st.history_json[1])["ppo/learning_rate"] == pytest.approx(learner.ppo.cfg.learning_rate)
        # actor-1 is deregistered: its late chunk is refused until it registers again.
        late = chunk_to_proto(make_chunk(n=2, policy_version=1), ChunkMeta("actor-1", "n2/square"))
        with pytest.raises(grpc.RpcError) as e:
            stub.SubmitChunk(late, timeout=10)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_registration_that_never_delivers_costs_nothing(learner):
    """A caller that registers (with the token) and never sends holds no round, however long
    actor_timeout_s (120 s here), and cannot fill the registration table against the run's
    actors (docs/reliability.md "No single caller stalls a run")."""
    ch, stub = _stub(learner)
    with ch:
        _register(stub, "fake", (("n1/square", 1), ("n2/square", 2)))  # before the first update
        _register(stub, "actor-0", (("n1/square", 1),))
        stub.SubmitChunk(chunk_to_proto(make_chunk(n=1), ChunkMeta("actor-0", "n1/square")), timeout=10)
        st = _status_after(stub, 1, timeout_s=60)
        assert st.updates == 1 and st.actors_timed_out == 0
        for v in (1, 2):  # and after it, registering again before every round
            _register(stub, "fake", (("n1/square", 1), ("n2/square", 2)))
            stub.SubmitChunk(
                chunk_to_proto(make_chunk(n=1, policy_version=v), ChunkMeta("actor-0", "n1/square")), timeout=10
            )
            st = _status_after(stub, v + 1, timeout_s=60)
            assert st.updates == v + 1 and st.actors_timed_out == 0
        waits = [h["service/round"] for h in map(json.loads, st.history_json)]
        assert waits == [0.0, 1.0, 2.0]
        # A full table: idle registrations make room for a new actor, one that delivered never does.
        learner.limits = replace(learner.limits, max_actors=3)
        _register(stub, "idle-1", (("n1/square", 1),))
        _register(stub, "actor-new", (("n2/square", 2),))  # table full (actor-0, fake, idle-1): evicts fake
        snapshot = learner.assembler.snapshot()
        assert snapshot["registered"] == ["actor-0", "actor-new", "idle-1"] and snapshot["evicted_total"] == 1
        stub.SubmitChunk(
            chunk_to_proto(make_chunk(n=2, policy_version=3), ChunkMeta("actor-new", "n2/square")), timeout=10
        )
        _register(stub, "actor-2", (("n1/square", 1),))  # evicts idle-1, then delivers
        stub.SubmitChunk(
            chunk_to_proto(make_chunk(n=1, policy_version=3), ChunkMeta("actor-2", "n1/square")), timeout=10
        )
        with pytest.raises(grpc.RpcError) as e:  # every registered actor has delivered: the cap holds
            _register(stub, "idle-3", (("n1/square", 1),))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        st = stub.Status(service_pb2.StatusRequest(), timeout=5)
        assert not st.registered_groups  # a monitor's poll carries no per-actor strings (issue 36)
        groups = stub.Status(service_pb2.StatusRequest(include_groups=True), timeout=5).registered_groups
        assert "actor-new/n2/square" in groups and "actor-2/n1/square" in groups
        text = urllib.request.urlopen(f"http://127.0.0.1:{st.metrics_port}/metrics", timeout=5).read().decode()
        assert "teamhoi_learner_evicted_registrations_total 2.0" in text


def test_non_finite_update_is_rolled_back_and_never_published(redis_url, tiny_learner, tmp_path):
    """Poisoning guard (docs/reliability.md): an update that leaves any weight non-finite (here a
    learning rate that overflows float32) is rolled back and counted; the version still
    advances, carrying the previous weights, and what is published and checkpointed is finite."""
    from teamhoi.train.checkpoint import load_newest

    diverging = PPOConfig(minibatch_size=64, epochs=3)
    diverging.learning_rate = 1e30  # past the config's limit on purpose: the update must blow up
    settings = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-rollback")
    svc = tiny_learner(settings, (1, 2), ["checkpoint_interval=1"], ppo=diverging, run_dir=tmp_path)
    try:
        ch, stub = _stub(svc)
        with ch:
            _register(stub, "actor-0", (("n1/square", 1), ("n2/square", 2)))
            for n in (1, 2):
                stub.SubmitChunk(
                    chunk_to_proto(make_chunk(n=n, seed=n), ChunkMeta("actor-0", f"n{n}/square")), timeout=30
                )
            st = _status_after(stub, 1)
        store = WeightStore(redis_url, "policy", prefix="t-rollback")
        _, v0 = store.fetch_state_dict(0)
        header, v1 = store.fetch_state_dict(1)
        text = urllib.request.urlopen(f"http://127.0.0.1:{st.metrics_port}/metrics", timeout=5).read().decode()
    finally:
        svc.stop()
    assert (st.updates, st.version, header.version) == (1, 1, 1)
    assert json.loads(st.history_json[0])["service/rejected_update"] == 1.0
    assert "teamhoi_learner_rejected_updates_total 1.0" in text
    for k, t in v1.items():  # v1 = v0's weights, finite
        assert torch.isfinite(t).all() and torch.equal(t, v0[k]), k
    ckpt = load_newest(tmp_path)[1]
    assert ckpt["iteration"] == 1
    assert all(torch.isfinite(t).all() for t in ckpt["learner"]["model"].values() if t.is_floating_point())


def _tmpfs(path, size: str):
    """A small tmpfs at `path` (root only); skips where mounting is not allowed."""
    import subprocess

    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")
    return path


def test_full_disk_checkpoint_is_a_warning_and_a_metric(redis_url, tiny_learner, tmp_path, caplog):
    """The learner's run folder on a 3 MiB tmpfs: the checkpoint of update 1 is written, then the
    disk is filled; the checkpoint of update 2 fails (warning + teamhoi_learner_checkpoint_failures_
    total), training goes on to update 3, and the newest loadable checkpoint is still update 1's.
    Checkpoints are written in the background (CheckpointWriter): a failed write is reported by
    the next checkpoint's submit (update 3's, which is then not written) and by the stop's."""
    import subprocess

    from teamhoi.train.checkpoint import list_checkpoints, load_newest

    disk = _tmpfs(tmp_path / "disk", "3m")
    try:
        settings = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-disk")
        svc = tiny_learner(settings, (1,), ["checkpoint_interval=1", "keep_checkpoints=3"], run_dir=disk)
        try:
            ch, stub = _stub(svc)
            with ch:
                _register(stub, "actor-0", (("n1/square", 1),))
                for v in range(3):
                    if v == 1:  # fill the disk after the first checkpoint
                        (disk / "filler").write_bytes(b"\0" * 64 * 1024)
                        subprocess.run(["dd", "if=/dev/zero", f"of={disk / 'filler2'}", "bs=64k"], capture_output=True)
                    chunk = replace(make_chunk(n=1, seed=v), policy_version=v)
                    stub.SubmitChunk(chunk_to_proto(chunk, ChunkMeta("actor-0", "n1/square")), timeout=30)
                    st = _status_after(stub, v + 1)
                    assert st.updates == v + 1 and st.healthy
                    deadline = time.monotonic() + 60
                    while not svc.checkpoint_writer.idle and time.monotonic() < deadline:
                        time.sleep(0.01)  # this update's write is done (or failed) before the next
            text = urllib.request.urlopen(f"http://127.0.0.1:{st.metrics_port}/metrics", timeout=5).read().decode()
        finally:
            svc.stop()
        assert "teamhoi_learner_checkpoint_failures_total 1.0" in text  # update 2's, reported with update 3's
        assert "the last checkpoint write failed" in caplog.text  # the stop's checkpoint of update 3
        assert [it for it, _ in list_checkpoints(disk / "policy")] == [1]
        assert load_newest(disk)[1]["iteration"] == 1
        assert not list((disk / "policy").glob("*.tmp"))  # no half-written debris left behind
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


KILLED_WRITER = r"""
import sys, torch
from teamhoi.train.checkpoint import save_checkpoint
run = sys.argv[1]
save_checkpoint(run, 1, {"w": torch.ones(4)})
print("first", flush=True)
save_checkpoint(run, 2, {"w": torch.zeros(200_000_000 // 4)})  # ~200 MB: killed while writing
"""


def test_checkpoint_write_killed_midway_leaves_previous_loadable(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from teamhoi.train.checkpoint import load_newest

    run = tmp_path / "run"
    folder = run / "policy"  # the run folder's layout (teamhoi.train.checkpoint_index)
    p = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(run)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "first"
    deadline = time.monotonic() + 60
    while not list(folder.glob("ckpt_00000002*.tmp")) and time.monotonic() < deadline:
        time.sleep(0.005)
    assert list(folder.glob("ckpt_00000002*.tmp")), "the second write never started"
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert not (folder / "ckpt_00000002.pt").exists()
    state = load_newest(run)[1]
    assert state["iteration"] == 1 and torch.equal(state["w"], torch.ones(4))


def test_time_based_checkpoints(redis_url, tiny_learner, tmp_path):
    """checkpoint_interval 0 (no iteration checkpoints) but checkpoint_every_s: the update after
    that much time is checkpointed."""
    from teamhoi.train.checkpoint import list_checkpoints

    settings = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-timeckpt", checkpoint_every_s=5.0)
    svc = tiny_learner(settings, (1,), run_dir=tmp_path)
    try:
        ch, stub = _stub(svc)
        with ch:
            _register(stub, "actor-0", (("n1/square", 1),))
            # 5 s, not 0.5: on a loaded machine the second update can come more than half a
            # second after the first checkpoint, which would make it due too
            time.sleep(5.1)
            stub.SubmitChunk(chunk_to_proto(make_chunk(n=1), ChunkMeta("actor-0", "n1/square")), timeout=30)
            _status_after(stub, 1)
            stub.SubmitChunk(
                chunk_to_proto(replace(make_chunk(n=1), policy_version=1), ChunkMeta("actor-0", "n1/square")),
                timeout=30,
            )
            _status_after(stub, 2)  # right after the first checkpoint: not due
            assert svc.checkpoint_writer.flush(timeout_s=60)  # written in the background
            during = [it for it, _ in list_checkpoints(tmp_path / "policy")]
    finally:
        svc.stop()
    assert during == [1]
    # stopping checkpoints the last completed update (a resume loses nothing)
    assert [it for it, _ in list_checkpoints(tmp_path / "policy")] == [1, 2]


def test_invented_rollout_metric_names_are_bounded_over_the_run(learner):
    """An actor inventing new rollout-metric names every round adds at most
    max_rollout_metrics names over the run to the exported labels and the history (issue
    32 item 5); the names every chunk carries are kept, the rest dropped and counted."""
    cap = learner.limits.max_rollout_metrics
    ch, stub = _stub(learner)

    def stat_labels():
        return {
            s.labels["stat"]
            for m in learner.metrics.registry.collect()
            if m.name == "teamhoi_learner_update_stat"
            for s in m.samples
        }

    labels = []
    with ch:
        _register(stub)
        for rnd in range(3):
            for n, group in ((1, "n1/square"), (2, "n2/square")):
                msg = chunk_to_proto(
                    make_chunk(n=n, policy_version=rnd, seed=rnd), ChunkMeta("actor-0", group, sequence=rnd)
                )
                msg.rollout_metrics["reward/task"] = 0.5  # what every honest chunk carries
                for i in range(200):  # 200 names of its own per chunk and round
                    msg.rollout_metrics[f"junk/r{rnd}n{n}/{i}"] = 1.0
                stub.SubmitChunk(msg, timeout=10)
            st = _status_after(stub, rnd + 1)
            assert st.updates == rnd + 1
            # the gauges are set right after the update count: wait for this update's last one
            deadline = time.monotonic() + 30
            while learner.metrics.stat.labels("service/update")._value.get() != rnd + 1:
                assert time.monotonic() < deadline, "update_stat never reached this update"
                time.sleep(0.05)
            labels.append({k for k in stat_labels() if k.startswith(("junk/", "reward/"))})
    # round 0 admits the first `cap` names (reward/task first: every chunk carries it); later
    # rounds' inventions add no label (an update's labels are its own statistics only)
    assert "reward/task" in labels[0] and len(labels[0]) == cap, len(labels[0])
    assert labels[1] == labels[2] == {"reward/task"}, (len(labels[1]), len(labels[2]))
    history = [json.loads(h) for h in st.history_json]
    assert all(sum(k.startswith(("junk/", "reward/")) for k in h) <= cap for h in history)
    assert history[1].keys() == history[2].keys()  # later rounds' inventions: no new field
    assert learner.metrics.dropped_rollout_metrics._value.get() == 3 * 400 - (cap - 1)


def _poison_chunk(bounds, fraction: float, policy_version: int, group: str):
    """A well-formed chunk whose every observation element sits at `fraction` of its bound
    (issue 32 item 3's probe), or at `fraction` itself when the bound is None."""
    c = make_chunk(n=1, seed=99, policy_version=policy_version)
    for col, part in (("obs_proprio", "proprio"), ("obs_object", "object"), ("obs_goal", "goal")):
        x = getattr(c, col)
        value = fraction if bounds is None else fraction * np.asarray(bounds.part(part), dtype=np.float32)
        setattr(c, col, np.broadcast_to(np.float32(value), x.shape).astype(np.float32).copy())
    return c, chunk_to_proto(c, ChunkMeta("poisoner", group))


def test_six_chunk_poisoning_probe_moves_the_normaliser_less_than_2x(learner, scrape, metric):
    """issue 32 item 3: six chunks of one registered actor with every observation at 0.99 of
    its bound (the probe sent 9.9e3 under the old single bound of 1e4, now refused) are
    dropped from the update and counted; the proprio normaliser's variance moves by less than
    2x in every element (folded in, they would have moved it by orders of magnitude), and the
    round goes on with the honest chunk."""
    from teamhoi.task.observation_bounds import observation_bounds

    bounds = observation_bounds(learner.cfg, P)
    norm = learner.ppo.model.obs_normalizer.norms["proprio"]
    ch, stub = _stub(learner)
    with ch:
        _register(stub, "actor-0", (("n1/square", 1),))
        for v in range(3):  # honest rounds: the normaliser's statistics
            stub.SubmitChunk(
                chunk_to_proto(make_chunk(n=1, seed=v, policy_version=v), ChunkMeta("actor-0", "n1/square")), timeout=10
            )
            _status_after(stub, v + 1)
        var0, unguarded = norm.var.clone(), copy.deepcopy(norm)
        groups = [(f"p{i}/square", 1) for i in range(6)]
        _register(stub, "poisoner", groups)
        _expect_invalid(stub, _poison_chunk(None, 9.9e3, 3, groups[0][0])[1], "obs_proprio")  # the old probe
        poison = [_poison_chunk(bounds, 0.99, 3, g) for g, _ in groups]
        for _, msg in poison:
            assert stub.SubmitChunk(msg, timeout=10).outcome == service_pb2.SUBMIT_ACCEPTED
        honest = make_chunk(n=1, seed=3, policy_version=3)
        stub.SubmitChunk(chunk_to_proto(honest, ChunkMeta("actor-0", "n1/square")), timeout=10)
        st = _status_after(stub, 4)
        text = scrape(st.metrics_port)
    ratio = float((norm.var / var0).max())
    rows = [torch.from_numpy(honest.obs_proprio.reshape(-1, P))] + [
        torch.from_numpy(c.obs_proprio.reshape(-1, P)) for c, _ in poison
    ]
    unguarded.update(torch.cat(rows))
    unguarded_ratio = float((unguarded.var / var0).max())
    print(f"\nproprio variance, max ratio over elements: guarded {ratio:.3f}, unguarded {unguarded_ratio:.3g}")
    assert ratio < 2.0 and unguarded_ratio > 10.0
    stats = json.loads(st.history_json[3])
    assert stats["service/outlier_chunks"] == 6.0 and stats["service/chunks"] == 1.0
    assert stats["service/rejected_update"] == 0.0  # dropped, not rolled back
    assert metric(text, "teamhoi_learner_outlier_chunks_total") == 6
    assert all(json.loads(h)["service/outlier_chunks"] == 0.0 for h in st.history_json[:3])  # honest: none


def test_a_background_checkpoint_holds_the_state_of_its_update(redis_url, tiny_learner, tmp_path):
    """The learner's checkpoint is written off the update path: what it holds is the state when
    it was taken, not what later updates make of the live tensors."""
    from teamhoi.train.checkpoint import load_newest

    settings = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-bgckpt")
    svc = tiny_learner(settings, (1,), run_dir=tmp_path)
    try:
        before = {k: v.clone() for k, v in svc.ppo.model.state_dict().items()}
        assert svc.checkpoint(1, force=True)
        with torch.no_grad():  # what the next update would do to the live weights, at once
            for p in svc.ppo.model.parameters():
                p.add_(1.0)
        assert svc.checkpoint_writer.flush(timeout_s=60)
    finally:
        svc.stop()
    saved = load_newest(tmp_path)[1]["learner"]["model"]
    assert saved.keys() == before.keys()
    for k, t in before.items():
        assert torch.equal(saved[k], t), k
