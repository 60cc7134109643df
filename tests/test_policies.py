"""The training pipeline and the policy runtime: observations, actions, environments, TD3, export, loading."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import onnx
import pytest
import torch

from perception.encoding import EncodingConfig
from policies.observations import (
    ObservationConfig,
    apply_action,
    cva_observation,
    rejoin_point,
    single_observation,
    trt_observation,
)
from policies.reference import Reference
from policies.runtime import PolicyLoadError, PolicyModel
from policies.training.envs import DualtrackVecEnv, EnvConfig
from policies.training.export import export_checkpoint
from policies.training.td3 import TD3Config, load_actor, train
from policies.training.train_cli import add_train_parser, run_train

OBS = ObservationConfig()
LINE = Reference(np.array([[0.0, 0.0, -2.0], [10.0, 0.0, -2.0]]), "polyline", 1.0)


# ---- observations -----------------------------------------------------------------------------------------


def test_trt_observation_layout_and_clipping():
    assert OBS.obs_dim("trt") == 24 and OBS.obs_dim("cva") == 189 and OBS.obs_dim("single") == 204
    command = np.array([0.75, 0.3, 0.0])
    obs = trt_observation(LINE, 1.0, np.array([1.0, 0.0, -2.0]), np.array([1.5, 0.0, -0.75]), command, OBS)
    assert obs.shape == (24,) and obs.dtype == np.float32
    errors = obs[:18].reshape(6, 3) * 3.0
    # e(t + k) = q_u - q(t + 0.2 k): the vehicle is on q(1.0), the look-ahead points are ahead of it
    np.testing.assert_allclose(errors[:, 0], -0.2 * np.arange(6), atol=1e-6)
    np.testing.assert_allclose(errors[:, 1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(obs[18:21], [1.0, 0.0, -0.5], atol=1e-6)  # measured velocity / 1.5
    np.testing.assert_allclose(obs[21:], [0.5, 0.2, 0.0], atol=1e-6)  # the command the action changes / 1.5
    far = trt_observation(LINE, 0.0, np.array([0.0, 30.0, -2.0]), np.zeros(3), np.zeros(3), OBS)
    norms = np.linalg.norm(far[:18].reshape(6, 3), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)  # clipped to 3 m, divided by 3 m


def test_cva_and_single_layouts():
    enc = np.full(EncodingConfig().shape, 0.5, np.float32)
    zero = np.zeros(3)
    obs = cva_observation(
        enc,
        np.array([0.0, 0.0, -2.0]),
        np.array([0.0, 0.75, 0.0]),
        np.array([0.0, 1.5, 0.0]),
        np.array([1.5, 0.0, -2.0]),
        OBS,
    )
    assert obs.shape == (189,)
    np.testing.assert_array_equal(obs[:180], 0.5)
    np.testing.assert_allclose(obs[180:183], [-0.5, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[183:], [0.0, 0.5, 0.0, 0.0, 1.0, 0.0], atol=1e-6)
    far = cva_observation(enc, zero, zero, zero, np.array([40.0, 0.0, 0.0]), OBS)
    assert np.isclose(np.linalg.norm(far[180:183]), 1.0)
    p, v, c = np.array([2.0, 0.5, -2.2]), np.array([0.3, 0.1, 0.0]), np.array([0.4, 0.0, 0.1])
    single = single_observation(enc, LINE, 2.0, p, v, c, OBS)
    assert single.shape == (204,)
    np.testing.assert_array_equal(single[180:], trt_observation(LINE, 2.0, p, v, c, OBS))
    with pytest.raises(ValueError):
        cva_observation(np.zeros(10), p, v, c, p, OBS)


def test_rejoin_point_is_ahead_and_clamped_to_the_goal():
    # behind the clock: 2 m beyond the clock's arc length
    np.testing.assert_allclose(rejoin_point(LINE, 3.0, np.array([1.0, 1.0, -2.0]), OBS), [5.0, 0.0, -2.0])
    # ahead of the clock: 2 m beyond the nearest point
    np.testing.assert_allclose(rejoin_point(LINE, 1.0, np.array([6.0, -1.0, -2.0]), OBS), [8.0, 0.0, -2.0])
    np.testing.assert_allclose(rejoin_point(LINE, 9.5, np.array([9.0, 0.0, -2.0]), OBS), LINE.goal)


def test_the_rejoin_lead_cap_holds_the_target_near_a_vehicle_behind_the_clock():
    capped = dataclasses.replace(OBS, rejoin_lead_m=1.0)
    # 4 m behind the clock (clock at 5 m, vehicle at 1 m): 1 m of the clock's lead, then 2 m on
    np.testing.assert_allclose(rejoin_point(LINE, 5.0, np.array([1.0, 1.0, -2.0]), capped), [4.0, 0.0, -2.0])
    # within the cap, as with none
    np.testing.assert_allclose(
        rejoin_point(LINE, 1.5, np.array([1.0, 1.0, -2.0]), capped), rejoin_point(LINE, 1.5, [1.0, 1.0, -2.0], OBS)
    )
    # ahead of the clock the cap changes nothing: 2 m beyond the nearest point
    np.testing.assert_allclose(rejoin_point(LINE, 1.0, np.array([6.0, -1.0, -2.0]), capped), [8.0, 0.0, -2.0])
    with pytest.raises(ValueError, match="rejoin_lead_m"):
        dataclasses.replace(OBS, rejoin_lead_m=-1.0)


def test_apply_action_limits():
    cmd = apply_action(np.zeros(3), np.array([1.0, -1.0, 0.5]), OBS)
    np.testing.assert_allclose(cmd, [0.08, -0.08, 0.04])
    np.testing.assert_allclose(apply_action(np.zeros(3), np.array([5.0, 0.0, 0.0]), OBS), [0.08, 0.0, 0.0])
    fast = apply_action(np.array([1.5, 0.0, 0.0]), np.array([1.0, 1.0, 0.0]), OBS)
    assert np.isclose(np.linalg.norm(fast), 1.5)
    cmd = np.zeros(3)
    for _ in range(100):
        cmd = apply_action(cmd, np.ones(3), OBS)
    assert np.linalg.norm(cmd) <= 1.5 + 1e-9
    with pytest.raises(ValueError):
        apply_action(np.zeros(3), np.array([np.nan, 0.0, 0.0]), OBS)


# ---- environments -----------------------------------------------------------------------------------------


def _roll(env: DualtrackVecEnv, steps: int, seed: int):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rewards = []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, (env.num_envs, 3)))
        out.append(obs)
        rewards.append(r)
    return np.stack(out), np.stack(rewards)


def test_trt_env_contract_and_determinism():
    cfg = EnvConfig(kind="trt", num_envs=3, line_length_m=(1.0, 1.5), extra_time_s=0.5)
    env = DualtrackVecEnv(cfg, seed=5)
    assert env.observation_space.shape == (3, 24) and env.action_space.shape == (3, 3)
    assert env.single_action_space.contains(env.single_action_space.sample(np.random.default_rng(0)))
    obs, info = env.reset(seed=5)
    assert obs.shape == (3, 24) and obs.dtype == np.float32 and info["stage"] == 1
    ended = []
    for _ in range(60):  # lines of at most 1.5 m at >= 0.5 m/s, plus 0.5 s: every episode ends
        obs, r, term, trunc, info = env.step(np.zeros((3, 3)))
        assert obs.shape == (3, 24) and r.shape == (3,) and term.dtype == bool and trunc.dtype == bool
        assert info["final_obs"].shape == (3, 24)
        ended.extend(info["episodes"])
        assert not term.any()  # trt episodes only end at the time limit
    assert ended and all(e["length"] > 0 for e in ended)
    a_obs, a_rew = _roll(DualtrackVecEnv(cfg, seed=0), 40, seed=11)
    b_obs, b_rew = _roll(DualtrackVecEnv(cfg, seed=99), 40, seed=11)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_rew, b_rew)
    c_obs, _ = _roll(DualtrackVecEnv(cfg, seed=0), 40, seed=12)
    assert not np.array_equal(a_obs, c_obs)
    env.set_stage(2)
    obs, _ = env.reset(seed=3)
    assert np.all(np.isfinite(obs))
    with pytest.raises(ValueError):
        env.set_stage(3)


def test_cva_env_sees_the_lidar_and_is_deterministic():
    cfg = EnvConfig(kind="cva", num_envs=2, stage=2)
    a_obs, a_rew = _roll(DualtrackVecEnv(cfg), 6, seed=4)
    b_obs, b_rew = _roll(DualtrackVecEnv(cfg), 6, seed=4)
    assert a_obs.shape == (7, 2, 189)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_rew, b_rew)
    enc = a_obs[0, :, :180]
    assert np.all((enc >= 0.0) & (enc <= 1.0)) and np.any(enc < 1.0)  # the ground and an obstacle are seen
    single = DualtrackVecEnv(EnvConfig(kind="single", num_envs=1), seed=1)
    obs, _ = single.reset(seed=1)
    assert obs.shape == (1, 204)


# ---- TD3, export, runtime ----------------------------------------------------------------------------------


# A tiny TD3 run's settings, and its environment: short lines, two vehicles.
TINY_TD3 = TD3Config(
    seed=3,
    total_timesteps=240,
    learning_starts=80,
    batch_size=32,
    hidden_sizes=(32, 32),
    checkpoint_every=120,
    eval_every=200,
    eval_episodes=2,
    log_every=200,
    updates_per_transition=0.5,
)
TINY_ENV = EnvConfig(kind="trt", num_envs=2, line_length_m=(1.0, 2.0), extra_time_s=0.5)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny TD3 run: 240 transitions, checkpointed, then resumed to 400, then exported."""
    out = tmp_path_factory.mktemp("td3")
    td3, env = TINY_TD3, TINY_ENV
    first = train(td3, env, out, progress=False)
    assert first["step"] == 240 and first["updates"] > 0
    actor_before, _ = load_actor(out / "checkpoint.pt")
    resumed = train(dataclasses.replace(td3, total_timesteps=400), env, out, resume=True, progress=False)
    assert resumed["step"] == 400 and resumed["updates"] > first["updates"]
    actor_after, _ = load_actor(out / "checkpoint.pt")
    changed = any(
        not torch.equal(a, b) for a, b in zip(actor_before.parameters(), actor_after.parameters(), strict=True)
    )
    assert changed, "training after the resume must move the actor"
    for name in ("episodes.csv", "eval.csv", "progress.json", "curves.png", "config.json"):
        assert (out / name).exists(), name
    path = export_checkpoint(out / "checkpoint.pt", out / "trt.onnx")
    return out, path, actor_after


def test_a_fine_tune_starts_from_the_checkpoints_networks_with_a_fresh_buffer(trained, tmp_path):
    """init_from: the networks come from the checkpoint, the counters and the buffer start empty, the
    loaded actor acts from the first transition (before learning_starts), and the run then learns."""
    out, _, _ = trained
    source, _ = load_actor(out / "checkpoint.pt")
    env = TINY_ENV
    td3 = dataclasses.replace(
        TINY_TD3, seed=5, total_timesteps=40, checkpoint_every=40, eval_every=1000, log_every=1000,
        init_from=str(out / "checkpoint.pt"),
    )  # fmt: skip
    first = train(td3, env, tmp_path / "fine", progress=False)
    assert first["step"] == 40 and first["updates"] == 0  # counters fresh; no update before learning_starts
    loaded, _ = load_actor(tmp_path / "fine" / "checkpoint.pt")
    assert all(torch.equal(a, b) for a, b in zip(source.parameters(), loaded.parameters(), strict=True))
    ck = torch.load(tmp_path / "fine" / "checkpoint.pt", weights_only=False)
    assert len(ck["replay"]["obs"]) == 40  # only this run's transitions
    # the loaded actor acted (plus noise), not uniform random actions: they lie near its own actions
    acts = ck["replay"]["act"]
    with torch.no_grad():
        mean_action = source(torch.from_numpy(ck["replay"]["obs"])).numpy()
    assert np.mean(np.abs(acts - mean_action)) < 0.2  # exploration noise 0.1; uniform actions would be ~0.6 off
    resumed = train(dataclasses.replace(td3, total_timesteps=160), env, tmp_path / "fine", resume=True, progress=False)
    assert resumed["updates"] > 0
    with pytest.raises(ValueError, match="another kind"):
        train(
            dataclasses.replace(td3, init_from=str(out / "checkpoint.pt")),
            EnvConfig(kind="cva", num_envs=1),
            tmp_path / "x",
            progress=False,
        )
    with pytest.raises(FileNotFoundError, match="init_from"):
        train(dataclasses.replace(td3, init_from=str(tmp_path / "none.pt")), env, tmp_path / "y", progress=False)


def test_exported_policy_loads_and_matches_torch(trained):
    _, path, actor = trained
    model = PolicyModel.load(path, "trt", OBS)
    assert model.info.obs_dim == 24 and model.info.kind == "trt" and model.info.train_config["env"]["kind"] == "trt"
    assert len(model.info.git_commit) >= 7
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs = rng.uniform(-1.0, 1.0, 24).astype(np.float32)
        onnx_action = model.act(obs)
        with torch.no_grad():
            torch_action = actor(torch.from_numpy(obs)[None]).numpy()[0]
        assert onnx_action.shape == (3,) and onnx_action.dtype == np.float32
        np.testing.assert_allclose(onnx_action, torch_action, atol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        model.act(np.full(24, np.nan, np.float32))
    with pytest.raises(ValueError, match="shape"):
        model.act(np.zeros(20, np.float32))


def test_mismatched_policies_are_refused(trained, tmp_path):
    _, path, _ = trained
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(path, "cva", OBS)
    assert err.value.field == "kind" and str(path) in str(err.value)
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(path, "trt", dataclasses.replace(OBS, version="dualtrack-obs-999"))
    assert err.value.field == "obs_version"
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(path, "trt", dataclasses.replace(OBS, max_accel_mps2=3.0))
    assert err.value.field == "action_scale_mps"
    # a file whose metadata claims another obs_dim
    model = onnx.load(str(path))
    for entry in model.metadata_props:
        if entry.key == "dualtrack.obs_dim":
            entry.value = "22"
    wrong_dim = tmp_path / "wrong_dim.onnx"
    onnx.save(model, str(wrong_dim))
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(wrong_dim, "trt", OBS)
    assert err.value.field == "obs_dim" and "wrong_dim.onnx" in str(err.value)
    # a file without metadata
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(bare, "trt", OBS)
    assert err.value.field == "kind"


def test_missing_and_corrupt_files_are_refused(trained, tmp_path):
    _, path, _ = trained
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(tmp_path / "nope.onnx", "trt", OBS)
    assert err.value.field == "file" and "nope.onnx" in str(err.value)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(path.read_bytes()[:200])
    with pytest.raises(PolicyLoadError) as err:
        PolicyModel.load(corrupt, "trt", OBS)
    assert err.value.field == "file" and "corrupt.onnx" in str(err.value)


def test_train_command_refuses_a_bad_config(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers(dest="command"))
    bad_key = tmp_path / "bad_key.yaml"
    bad_key.write_text("td3:\n  learning_rat: 0.001\n")
    args = parser.parse_args(["train", "trt", "--config", str(bad_key), "--out", str(tmp_path / "out")])
    assert run_train(args) == 2
    assert "learning_rat" in capsys.readouterr().err
    bad_type = tmp_path / "bad_type.yaml"
    bad_type.write_text("env:\n  num_envs: '4'\n")
    args = parser.parse_args(["train", "trt", "--config", str(bad_type), "--out", str(tmp_path / "out")])
    assert run_train(args) == 2
    assert "num_envs" in capsys.readouterr().err
    args = parser.parse_args(["train", "trt", "--out", str(tmp_path / "none"), "--resume"])
    assert run_train(args) == 2
    assert not (tmp_path / "out").exists()
    for name, content in (("missing", None), ("garbage", b"not a checkpoint")):
        ckpt = tmp_path / f"{name}.pt"
        if content is not None:
            ckpt.write_bytes(content)
        bad_init = tmp_path / f"init_{name}.yaml"
        bad_init.write_text(f"td3:\n  init_from: {ckpt}\n")
        args = parser.parse_args(["train", "trt", "--config", str(bad_init), "--out", str(tmp_path / "out")])
        assert run_train(args) == 2
        assert "init_from" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_train_cli_kinds_match_the_observations():
    from policies.observations import KINDS
    from policies.training import train_cli

    assert tuple(train_cli.KINDS) == tuple(KINDS)


def test_command_delay_holds_the_command_back():
    def speed_after(delay: int, steps: int) -> float:
        cfg = EnvConfig(
            kind="trt",
            num_envs=1,
            command_delay_steps=(delay, delay),
            time_constant_s=(0.1, 0.1),
            velocity_noise_mps=0.0,
        )
        env = DualtrackVecEnv(cfg, seed=2)
        env.reset(seed=2)
        for _ in range(steps):
            env.step(np.array([[1.0, 0.0, 0.0]]))
        return float(env._episodes[0].model.state.velocity_ned[0])

    fast, held = speed_after(0, 3), speed_after(3, 3)
    assert fast > 0.03
    assert abs(held) < 0.2 * fast  # the first command reaches the model only at step 4


def test_demonstrations_fill_the_buffer_with_the_experts_actions(tmp_path):
    """The apf expert's transitions prefill the replay buffer: each stage's episodes are logged as
    demonstrations, and the actions are what reaches the expert's command within the action bounds."""
    import csv

    from policies.baselines import PotentialFieldAgent
    from policies.training.td3 import ReplayBuffer, _CsvLog, _fill_with_demonstrations

    env_cfg = EnvConfig(kind="cva", num_envs=2, cva_max_steps=30)
    rb = ReplayBuffer(1000, env_cfg.observation.obs_dim("cva"), 3)
    _fill_with_demonstrations(TD3Config(demo_transitions=180, seed=1), env_cfg, rb, _CsvLog(tmp_path / "e.csv"))
    assert rb.size == 180
    stages = {row["stage"] for row in csv.DictReader((tmp_path / "e.csv").open())}
    assert stages == {"demo-1", "demo-2", "demo-3"}
    env = DualtrackVecEnv(env_cfg, seed=4)
    env.reset(seed=4)
    experts = [PotentialFieldAgent(env.episode_reference(i)) for i in range(2)]
    actions = env.expert_actions(experts)
    assert actions.shape == (2, 3) and np.all(np.abs(actions) <= 1.0)


def test_a_policy_path_that_is_not_a_regular_file_is_refused_at_once(tmp_path):
    """A FIFO, a device or a folder where a policy file should be is refused without waiting or reading."""
    import os
    import threading

    fifo = tmp_path / "fifo.onnx"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.onnx"
    zero.symlink_to("/dev/zero")
    results = []

    def attempt():
        for path in (fifo, zero, tmp_path, tmp_path / "missing.onnx"):
            with pytest.raises(PolicyLoadError) as err:
                PolicyModel.load(path, "trt", ObservationConfig())
            results.append(str(err.value))

    thread = threading.Thread(target=attempt, daemon=True)
    thread.start()
    thread.join(20.0)
    assert len(results) == 4, "a policy load blocked"
    assert "not a regular file" in results[0] and "not a regular file" in results[1]
    assert "no such policy file" in results[3]


def _run_record(out) -> dict:
    """What a training run produced, less its wall times: networks, buffer, counters, logs."""
    import csv

    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    state = {k: v for k, v in ck["state"].items() if k not in ("wall_s", "learner_wait_s")}

    def rows(name):
        with (out / name).open() as f:
            return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]

    return {
        "actor": {k: v.numpy() for k, v in ck["actor"].items()},
        "qf1": {k: v.numpy() for k, v in ck["qf1"].items()},
        "replay": ck["replay"],
        "state": state,
        "episodes": rows("episodes.csv"),
        "eval": rows("eval.csv"),
    }


@pytest.mark.parametrize(
    "kind, total, starts",
    [("trt", 240, 80), ("cva", 96, 40)],
)
def test_a_collector_process_trains_bit_for_bit_as_the_inline_one(tmp_path, kind, total, starts):
    """The collector in its own process (the two cores at once) and in the learner's (one after the other)
    give the same run: the same transitions, episodes, evaluations, updates and weights, bit for bit."""
    td3 = dataclasses.replace(
        TINY_TD3, total_timesteps=total, learning_starts=starts, round_steps=10, eval_every=total // 2,
        checkpoint_every=total,
    )  # fmt: skip
    env = TINY_ENV if kind == "trt" else EnvConfig(kind="cva", num_envs=2, cva_max_steps=30)
    runs = {}
    for collector in ("inline", "process"):
        out = tmp_path / collector
        summary = train(dataclasses.replace(td3, collector=collector), env, out, progress=False)
        assert summary["step"] == total and summary["updates"] == (total - starts) * td3.updates_per_transition
        runs[collector] = _run_record(out)
    a, b = runs["inline"], runs["process"]
    assert a["state"] == b["state"]
    assert a["episodes"] == b["episodes"] and len(a["episodes"]) > 0
    assert a["eval"] == b["eval"] and len(a["eval"]) == 2  # mid-run and final
    for net in ("actor", "qf1"):
        for key in a[net]:
            np.testing.assert_array_equal(a[net][key], b[net][key], err_msg=f"{net}.{key}")
    for key in a["replay"]:
        np.testing.assert_array_equal(a["replay"][key], b["replay"][key], err_msg=f"replay.{key}")


def test_a_collector_that_fails_stops_the_run_with_its_error(tmp_path):
    """A collector process that raises (here: actions of the wrong shape from a broken environment
    configuration is hard to make, so a request it does not know) is a WorkerError in the learner, and the
    worker is gone afterwards."""
    from policies.training.collect import CollectorSpec, ProcessCollector
    from sitl.harness.parallel import WorkerError

    spec = CollectorSpec(TINY_ENV, 1, (8,), 0.1, 0, 1, 10_000)
    collector = ProcessCollector(spec)
    try:
        collector.submit(("no such request",))
        with pytest.raises(WorkerError, match="unknown collector request"):
            collector.take()
    finally:
        collector.close()


def test_episodes_are_randomised_around_both_vehicles_with_wind_and_lossy_scans():
    """Each episode of the shipped pi_cva configuration draws its vehicle (time constant, dead time,
    acceleration limit), its wind and its sensor loss within the configured ranges: both the simple model
    and the JSBSim vehicle's figures are inside them, and some episodes have wind, gusts and scans with
    sectors missing, which the decision core's sector memory sees as flight does. EnvConfig's defaults
    are the environment before that: no wind, whole scans, no crossing obstacle, the planar heuristic."""
    from pathlib import Path

    from policies.training.config import load_train_config

    _, cfg = load_train_config(Path(__file__).resolve().parents[1] / "policies" / "configs" / "cva.yaml", "cva")
    cfg = dataclasses.replace(cfg, num_envs=1, stage=2)
    assert cfg.time_constant_s[0] < 0.15 and 0.475 < cfg.time_constant_s[1]  # simple 0.15 s, JSBSim 0.475 s
    assert cfg.command_delay_steps[1] * 0.04 > 0.18  # JSBSim's dead time
    assert cfg.accel_limit_mps2[0] < 2.0 < cfg.accel_limit_mps2[1] and cfg.wind_mps[1] >= 5.0
    env = DualtrackVecEnv(cfg, seed=11)
    taus, accels, winds, gusts, delays, losses = set(), set(), [], 0, set(), []
    for _ in range(40):
        env._reset_one(0)
        ep = env._episodes[0]
        taus.add(ep.model.time_constant_s)
        accels.add(ep.model.limits.acc_hor_mps2)
        winds.append(float(np.linalg.norm(ep.model._wind_ned)))
        gusts += ep.model._turbulence
        delays.add(len(ep.pending_cmds))
        losses.append(ep.sector_loss)
    assert len(taus) == 40 and len(accels) == 40 and len(delays) >= 5
    assert all(cfg.time_constant_s[0] <= t <= cfg.time_constant_s[1] for t in taus)
    assert 0 < sum(w > 0 for w in winds) < 40 and max(winds) <= 5.0 and 0 < gusts
    assert 0 < sum(x > 0 for x in losses) < 40
    plain = EnvConfig(kind="cva")
    assert (plain.wind_probability, plain.sector_loss_probability, plain.moving_probability) == (0.0, 0.0, 0.0)
    assert plain.heuristic_form == "azimuth" and plain.reward.alpha_dev == 0.0
    # a lossy episode: its scans carry a Coverage with sectors missing, and what was lost holds no point
    env = DualtrackVecEnv(dataclasses.replace(cfg, sector_loss_probability=1.0, sector_loss=(0.5, 0.5)), seed=2)
    env.reset(seed=2)
    for _ in range(3):
        env.step(np.zeros((1, 3)))
    cloud = env._episodes[0].cloud
    assert cloud.coverage is not None and 20 < len(cloud.coverage.missing) < 52
    from perception.cloud import sector_of

    assert not np.isin(sector_of(cloud.points_sensor, cloud.coverage.sector_count), cloud.coverage.missing).any()


def test_moving_obstacles_cross_the_line_and_3d_worlds_hold_a_structure_across_it():
    """From stage 2 some worlds hold an obstacle that crosses the line to the goal at up to 0.5 m/s; in
    cva stage 4 half the worlds hold a beam, a window, a bridge, a ceiling or a hoop across the line. In
    every world the start and the goal are clear."""
    from policies.reference import Reference as Ref

    env = DualtrackVecEnv(EnvConfig(kind="cva", num_envs=1, stage=4, moving_probability=0.5), seed=5)
    moving, kinds = 0, set()
    for _ in range(60):
        env._reset_one(0)
        ep = env._episodes[0]
        world = ep.world
        assert np.all(world.clearance(np.stack([ep.reference.start, ep.goal_ned])) > 0.45)
        for o in world.obstacles:
            if o.moving:
                moving += 1
                speed = float(np.linalg.norm(o.velocity_ned))
                assert 0.1 <= speed <= 0.5
                # it crosses the line: its track passes within its radius of the line, square to it
                flat = np.array([1.0, 1.0, 0.0])  # seen from above
                line = Ref(np.stack([ep.reference.start * flat, ep.goal_ned * flat]), "polyline", 1.0)
                track = (np.asarray(o.spec.center) + np.outer(np.linspace(0.0, 60.0, 1201), o.velocity_ned)) * flat
                assert line.distance_to_window(track, 0.0, line.duration_s).min() < 0.05
            kinds.add(o.spec.kind)
    assert moving > 5 and {"box", "hoop", "cylinder"} <= kinds
    assert env.placement_failures == 0


def test_a_model_card_records_the_training_commits_the_episodes_and_how_to_reproduce(trained):
    """The card of an exported run names the commit each part of the training ran at (the start and the
    resume), whether its tree was dirty, the episodes, the randomisation and the command that reproduces it."""
    import json as _json

    from policies.training.model_card import _meta, card
    from policies.training.provenance import git_commit

    out, path, _ = trained
    text = card(path, out, None, "Status: a test.", "policies/configs/trt.yaml")
    commit, _ = git_commit()
    code = _json.loads(_meta(path)["train_config"])["code"]
    assert f"trained at `{commit[:7]}`" in text and "from step 240" in text  # started, then resumed at 240
    assert "episodes;" in text and "acceleration limit" in text and "wind" in text
    assert "| reproduce | `dualtrack train trt --config policies/configs/trt.yaml --seed 3`" in text
    assert [c["step"] for c in code] == [0, 240] and all(c["git_commit"] == commit for c in code)


def test_an_evaluation_pending_at_a_checkpoint_is_made_on_resume_and_another_environment_is_refused(tmp_path):
    """A checkpoint carries the evaluations not yet recorded (with their weights): a run stopped after it
    and resumed records the same evaluation, number for number, as the run that went on. Resuming under
    another environment configuration is refused, naming the fields."""
    import csv
    import shutil

    # rounds of 50 steps x 2 vehicles: a checkpoint and an evaluation at 100 and 200
    td3 = dataclasses.replace(TINY_TD3, total_timesteps=240, checkpoint_every=100, eval_every=100, collector="inline")
    copies = tmp_path / "at100"

    def keep_first(out):
        if not copies.exists():
            shutil.copytree(out, copies)

    train(td3, TINY_ENV, tmp_path / "whole", progress=False, on_checkpoint=keep_first)
    ck = torch.load(copies / "checkpoint.pt", weights_only=False)
    assert ck["state"]["step"] == 100 and [r["step"] for r in ck["state"]["pending_evals"]] == [100]
    (copies / "eval.csv").unlink(missing_ok=True)
    train(td3, TINY_ENV, copies, resume=True, progress=False)

    def evals(folder):
        with (folder / "eval.csv").open() as f:
            return {r["step"]: {k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)}

    assert evals(copies)["100"] == evals(tmp_path / "whole")["100"]
    with pytest.raises(ValueError, match="another environment .*wind_probability"):
        train(td3, dataclasses.replace(TINY_ENV, wind_probability=0.5), copies, resume=True, progress=False)
