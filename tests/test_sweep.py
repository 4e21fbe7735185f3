"""Sweeps (fp_jax.learn.sweep): grid/expand bookkeeping, the jitted sharded run on the toy env, padding,
sharded (4 forced host CPU devices, subprocess) vs unsharded, bad --grid errors, multi-host flags."""

import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _sweep_sharded_check import AXES, N_EPISODES, N_SEEDS, case

from fp_jax.learn import sweep
from fp_jax.learn.ddpg import Hyper

HERE = Path(__file__).resolve().parent
G = len(AXES["actor_lr"])
N = G * N_SEEDS


# ------------------------------------------------------------------ grid / expand / parse_grid


def test_grid_is_the_cartesian_product_first_axis_slowest():
    base = Hyper(tau=0.02)
    h, configs = sweep.grid(base, actor_lr=[1e-4, 3e-4], sigma=[0.1, 0.2, 0.3], updates_per_step=[2])
    chex.assert_shape(jax.tree_util.tree_leaves(h), (6,))
    chex.assert_type([h.actor_lr, h.sigma, h.tau, h.gamma], jnp.float32)
    chex.assert_type(h.updates_per_step, jnp.int32)
    assert configs == [{"actor_lr": a, "sigma": s, "updates_per_step": 2} for a in (1e-4, 3e-4) for s in (0.1, 0.2, 0.3)]
    np.testing.assert_array_equal(h.actor_lr, np.float32([1e-4] * 3 + [3e-4] * 3))
    np.testing.assert_array_equal(h.sigma, np.float32([0.1, 0.2, 0.3] * 2))
    np.testing.assert_array_equal(h.updates_per_step, [2] * 6)
    np.testing.assert_array_equal(h.tau, np.float32([0.02] * 6))  # unswept fields keep the base value
    np.testing.assert_array_equal(h.critic_lr, np.float32([base.critic_lr] * 6))
    h1, c1 = sweep.grid(base)
    assert c1 == [{}] and h1.actor_lr.shape == (1,)


@pytest.mark.parametrize(
    "axes, match",
    [
        ({"actor_rate": [1e-4]}, "unknown Hyper field 'actor_rate'"),
        ({"actor_lr": []}, "has no values"),
        ({"actor_lr": ["fast"]}, "'fast' is not a number"),
        ({"actor_lr": [True]}, "is not a number"),
        ({"actor_lr": 1e-4}, "expected a sequence"),
        ({"tau": [float("nan")]}, "not finite"),
        ({"updates_per_step": [2.5]}, "non-negative integer"),
        ({"sigma": [0.1, 0.1]}, "repeats a value"),
    ],
)
def test_grid_rejects_bad_axes(axes, match):
    with pytest.raises(ValueError, match=match):
        sweep.grid(Hyper(), **axes)


def test_parse_grid_values_and_errors():
    assert sweep.parse_grid(["actor_lr=1e-4,3e-4", "updates-per-step=4, 8"]) == {
        "actor_lr": [1e-4, 3e-4], "updates_per_step": [4, 8]}
    for spec, match in [
        (["actor_lr"], "expected FIELD=v1,v2"),
        (["=1"], "expected FIELD=v1,v2"),
        (["lr=1e-4"], "unknown Hyper field 'lr'"),
        (["actor_lr="], "no values for 'actor_lr'"),
        (["actor_lr=,"], "no values"),
        (["actor_lr=1e-4,abc"], "'abc' of 'actor_lr' is not a number"),
        (["tau=0.1", "tau=0.2"], "given twice"),
        (["gamma=inf"], "not finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            sweep.parse_grid(spec)


def test_expand_every_config_with_every_seed():
    h, _ = sweep.grid(Hyper(), actor_lr=[1e-4, 3e-4], gamma=[0.9, 0.99])
    keys = sweep.seed_keys(0, 3)
    fh, fk = sweep.expand(h, keys)
    chex.assert_shape(jax.tree_util.tree_leaves(fh), (12,))
    chex.assert_shape(fk, (12, 2))
    for g in range(4):
        for s in range(3):
            np.testing.assert_array_equal(fk[g * 3 + s], keys[s])
            assert float(fh.actor_lr[g * 3 + s]) == float(h.actor_lr[g])
            assert float(fh.gamma[g * 3 + s]) == float(h.gamma[g])
    assert len({tuple(np.asarray(k)) for k in keys}) == 3  # independent keys, no shared dummy seed
    np.testing.assert_array_equal(sweep.seed_keys(0, 3), keys)
    with pytest.raises(ValueError, match="keys repeat"):
        sweep.expand(h, jnp.stack([keys[0], keys[0]]))
    with pytest.raises(ValueError, match="positive int"):
        sweep.seed_keys(0, 0)


# ------------------------------------------------------------------ run on one device


@pytest.fixture(scope="module")
def toy():
    return case()


@pytest.fixture(scope="module")
def runner(toy):
    return sweep.Sweep(toy[0], devices=1)


@pytest.fixture(scope="module")
def metrics(toy, runner):
    _, keys, hypers, params = toy
    return runner(keys, hypers, params)


def test_run_shapes_dtypes_and_independent_seeds(metrics):
    m = metrics
    assert all(isinstance(x, np.ndarray) for x in jax.tree_util.tree_leaves(m))
    chex.assert_shape([m["reward_mean"], m["n_updates"], m["critic_loss"]], (N, N_EPISODES))
    chex.assert_shape(m["rewards"], (N, N_EPISODES, 10))
    chex.assert_shape(m["actions"], (N, N_EPISODES, 10, 3))
    chex.assert_type(m["rewards"], np.float32)
    assert np.all(np.isfinite(m["rewards"]))
    r = sweep.unflatten(m, G, N_SEEDS)["rewards"]  # (G, S, E, L)
    for g in range(G):
        for s in range(N_SEEDS - 1):
            assert not np.array_equal(r[g, s], r[g, s + 1])
    # same seed, different actor_lr: identical before the first update (episode 1), apart after
    np.testing.assert_array_equal(r[0, :, 0], r[1, :, 0])
    assert not np.array_equal(r[0, :, -1], r[1, :, -1])


def test_run_repeats_bit_for_bit_and_equals_plain_vmap(toy, runner, metrics):
    """The same sweep again: bit for bit. Plain vmap of the same training: integer metrics
    bitwise, floats to float32 rounding (the two are different XLA programs: measured bitwise
    equal at XLA's default backend level, floats up to 2e-6 apart at the suite's level 0, as the
    sharded run below)."""
    train_fn, keys, hypers, params = toy
    again = runner(keys, hypers, params)
    plain = jax.device_get(jax.jit(jax.vmap(train_fn, in_axes=(0, 0, None)))(keys, hypers, params)[1])
    for a, b, c in zip(jax.tree_util.tree_leaves(metrics), jax.tree_util.tree_leaves(again),
                       jax.tree_util.tree_leaves(plain)):
        np.testing.assert_array_equal(a, b)
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, c)
        else:
            np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6)


def test_bad_inputs_name_the_problem(toy):
    train_fn, keys, hypers, params = toy
    n = len(jax.devices())
    with pytest.raises(ValueError, match=f"first {n + 1} devices, but {n} are available"):
        sweep.Sweep(train_fn, devices=len(jax.devices()) + 1)
    with pytest.raises(ValueError, match="first 0 devices"):
        sweep.Sweep(train_fn, devices=0)
    s = sweep.Sweep(train_fn, devices=1)
    with pytest.raises(ValueError, match="hypers have leading length 6 but keys have 3"):
        s.place(keys[:3], hypers, params)
    assert s.padded_length(5) == 5


# ------------------------------------------------------------------ sharded over 4 host CPU devices


def _cpu_devices_env(n: int) -> dict:
    """Environment for a subprocess that forces n host CPU devices (keeping other XLA flags)."""
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()
    return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")


@pytest.fixture(scope="module")
def sharded_vs_unsharded(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "out.npz"
    env = _cpu_devices_env(4)
    proc = subprocess.run([sys.executable, str(HERE / "_sweep_sharded_check.py"), str(out)], env=env,
                          capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return dict(np.load(out))


def test_sharded_sweep_pads_and_has_no_cross_device_traffic(sharded_vs_unsharded):
    z = sharded_vs_unsharded
    assert int(z["n_devices"]) == 4
    assert int(z["padded_length"]) == 8  # 6 padded to a multiple of 4 ...
    np.testing.assert_array_equal(z["shard_rows"], [2, 2, 2, 2])  # ... 2 rows on each device
    assert list(z["collectives"]) == [""], f"collectives in the sharded program: {z['collectives']}"
    chex.assert_shape(z["sharded/['rewards']"], (N, N_EPISODES, 10))  # padding dropped


def test_sharded_equals_unsharded_per_seed(sharded_vs_unsharded, metrics):
    """Integer/bool metrics and everything before the first DDPG update (episode 1) are bitwise
    equal; later floats agree to float32 rounding (XLA CPU compiles the partitioned program's
    fusions differently, measured max |diff| ~2e-7 after 3 episodes)."""
    z = sharded_vs_unsharded
    keys = [k[len("sharded/"):] for k in z if k.startswith("sharded/")]
    assert "['rewards']" in keys and "['n_updates']" in keys
    for k in keys:
        a, b = z["sharded/" + k], z["unsharded/" + k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b, err_msg=k)
        else:
            if a.ndim >= 2:
                np.testing.assert_array_equal(a[:, 0], b[:, 0], err_msg=f"{k}, episode 1")
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=k)
    # and the subprocess's unsharded run is this process's run of the same sweep
    for k in ("['rewards']", "['n_updates']", "['actions']"):
        a = z["unsharded/" + k]
        b = metrics[k[2:-2]]
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=k)


@pytest.fixture(scope="module")
def two_processes(tmp_path_factory):
    """The sweep over 2 processes x 2 host CPU devices (jax.distributed on localhost, gloo)."""
    import socket

    out = tmp_path_factory.mktemp("sweep_mp") / "out"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = _cpu_devices_env(2)
    procs = [subprocess.Popen([sys.executable, str(HERE / "_sweep_sharded_check.py"), str(out), f"127.0.0.1:{port}",
                               "2", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=900)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], "\n".join(f"--- process {i}:\n{log[-3000:]}" for i, log in enumerate(logs))
    return [dict(np.load(f"{out}.{i}.npz")) for i in range(2)]


def test_two_processes_gather_the_same_results_as_one(two_processes, sharded_vs_unsharded):
    """2 hosts x 2 devices (jax.distributed, process_allgather) = 1 host x 4 devices, bit for bit."""
    one = sharded_vs_unsharded
    for i, z in enumerate(two_processes):
        assert (int(z["n_devices"]), int(z["process_count"]), int(z["local_devices"])) == (4, 2, 2)
        keys = [k for k in z if k.startswith("sharded/")]
        assert set(keys) == {k for k in one if k.startswith("sharded/")}
        for k in keys:
            np.testing.assert_array_equal(z[k], one[k], err_msg=f"process {i}: {k}")


# ------------------------------------------------------------------ multi-host settings


def test_distributed_settings_from_flags_and_env():
    assert sweep.distributed_settings(environ={}) is None
    assert sweep.initialize_distributed(environ={}) is False  # no-op when unset
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert sweep.distributed_settings(environ=env) == ("10.0.0.1:1234", 2, 1)
    assert sweep.distributed_settings(process_id=0, environ=env) == ("10.0.0.1:1234", 2, 0)  # flag wins
    assert sweep.distributed_settings("auto", environ={}) == ("auto", None, None)
    for kw, match in [
        ({"coordinator_address": "h:1"}, "JAX_NUM_PROCESSES, JAX_PROCESS_ID not set"),
        ({"coordinator_address": "host", "num_processes": 2, "process_id": 0}, "must be host:port"),
        ({"coordinator_address": "h:1", "num_processes": 2, "process_id": 2}, "0 <= process_id < num_processes"),
        ({"coordinator_address": "h:1", "num_processes": "two", "process_id": 0}, "must be integers"),
    ]:
        with pytest.raises(ValueError, match=match):
            sweep.distributed_settings(environ={}, **kw)


# ------------------------------------------------------------------ experiments.sweep CLI


def test_cli_parses_typed_config_and_grid():
    from experiments import sweep as cli

    cfg, axes = cli.parse([])
    assert isinstance(cfg, cli.SweepConfig) and cfg.grid == ()
    assert axes == {"actor_lr": [1e-4, 3e-4]}
    cfg, axes = cli.parse(["--task", "straight_line", "--seeds", "4", "--grid", "actor_lr=1e-4,3e-4",
                           "--grid", "critic_lr=1e-3,3e-3", "--devices", "2", "--episodes", "5",
                           "--n-steps", "6", "--updates-per-step", "8"])
    assert (cfg.task, cfg.seeds, cfg.devices, cfg.episodes, cfg.n_steps, cfg.updates_per_step) == (
        "straight_line", 4, 2, 5, 6, 8)
    assert axes == {"actor_lr": [1e-4, 3e-4], "critic_lr": [1e-3, 3e-3]}
    h, configs = sweep.grid(Hyper(), **axes)
    assert len(configs) == 4 and h.critic_lr.shape == (4,)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--grid", "actor_rate=1e-4"], "unknown Hyper field 'actor_rate'"),
        (["--grid", "actor_lr="], "no values for 'actor_lr'"),
        (["--grid", "actor_lr=1e-4,fast"], "'fast' of 'actor_lr' is not a number"),
        (["--grid", "actor_lr"], "expected FIELD=v1,v2"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--task", "circle"], "--task must be one of"),
    ],
)
def test_cli_rejects_bad_flags_with_a_message(argv, message, capsys):
    from experiments import sweep as cli

    with pytest.raises(SystemExit) as e:
        cli.parse(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_summary_numbers():
    from experiments import sweep as cli

    rng = np.random.default_rng(0)
    rewards = rng.uniform(0.2, 0.9, size=(2, 5, 4)).astype(np.float32)  # (G, S, E)
    rows = cli.summarize(rewards)
    for g, r in enumerate(rows):
        first, last = rewards[g, :, 0], rewards[g, :, -1]
        assert r["first"] == pytest.approx(float(sorted(first)[2]))  # median of 5
        assert r["last"] == pytest.approx(float(sorted(last)[2]))
        assert r["gain_last_over_first"] == pytest.approx(float(sorted(last / first)[2]), rel=1e-6)
        assert r["spread_last"] == pytest.approx(float(last.max() - last.min()))
    text = cli.table([{"actor_lr": 1e-4}, {"actor_lr": 3e-4}], rows)
    assert "actor_lr=0.0001" in text and "actor_lr=0.0003" in text and len(text.splitlines()) == 3


def test_cli_report_writes_metrics_and_figure(tmp_path, capsys):
    """The CLI's report on the toy env (same interface as the printing env): table, json, figure."""
    import json

    from experiments import sweep as cli
    from fp_jax.testing.toy_env import ToyEnv, make_params

    cfg = cli.SweepConfig(seeds=2, episodes=2, updates_per_step=2, grid=("sigma=0.1,0.2",), out=str(tmp_path / "sweep"))
    axes = sweep.parse_grid(cfg.grid)
    summary = cli.report(cfg, axes, ToyEnv(), make_params())
    folder = tmp_path / "sweep"
    saved = json.loads((folder / "metrics.json").read_text())
    assert (folder / "reward_curves.png").stat().st_size > 0
    rewards = np.asarray(saved["episode_reward_mean"])
    chex.assert_shape(rewards, (2, 2, 2))  # (configs, seeds, episodes)
    assert saved["configs"] == [{"sigma": 0.1}, {"sigma": 0.2}] and saved["n_devices"] == len(jax.devices())
    for row, expected in zip(saved["summary"], cli.summarize(rewards)):
        assert row["first"] == pytest.approx(expected["first"]) and row["last"] == pytest.approx(expected["last"])
    np.testing.assert_array_equal(np.asarray(saved["n_updates"])[:, :, 0], 0)  # warmup: none in episode 1
    assert np.all(np.asarray(saved["n_updates"])[:, :, 1] == 2 * 5)  # 5 steps of episode 2 x 2 updates
    assert saved["throughput"]["trainings_per_s"] > 0 and saved["compile_s"] > 0
    assert summary["summary"] == saved["summary"]
    out = capsys.readouterr().out
    assert "sigma=0.1" in out and "trainings/s" in out
    assert "episode   1/2" in out and "episode   2/2" in out  # one progress line per episode, all 4 runs in it
