"""The held-out evaluation (experiments.evaluate) and the pre-training (experiments.pretrain) on
a tiny task (a 12 mm line in 3 moves, 1 s settle: the machinery, not the numbers): the plant
sampler is seeded and disjoint from the training distribution, every method's rows exist for
every plant and print with finite numbers, the feedforward prints repeat, the headroom search is
never worse than the feedforward print, the batched run equals the Method protocol's prints one
by one, a pre-trained policy round-trips and is refused for another task, and the evaluation's
flags are checked."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import evaluate, pretrain as pretrain_entry
from fp_jax.learn import learners, methods, pretrain
from fp_jax.sim import plants
from fp_jax.task.tasks import get_task

REQUIRED = ("method", "task", "plant", "print", "dev_mean_mm", "dev_max_mm", "reward_mean", "reward_final", "diverged")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    csv = d / "tiny_line.csv"
    csv.write_text("x,z\n0,0\n0.004,0.012\n")
    cfg = evaluate.EvalConfig(tasks=(), curve_points=str(csv), plants=2, prints=2, seeds=1, headroom_pop=4,
                              n_steps=3, settle_s=1.0, correction_m=2e-3, max_correction_step_m=2e-3, v_min_frac=0.9,
                              out=str(d / "eval"))
    return cfg, csv, d


@pytest.fixture(scope="module")
def result(tiny):
    cfg, _, _ = tiny
    return evaluate.run(cfg)


def test_heldout_plants_are_seeded_and_disjoint_from_training():
    a, b = plants.heldout_plants(12), plants.heldout_plants(12)
    assert a == b and len({tuple(sorted(p.items())) for p in a}) == 12
    assert all(plants.split_of(p) == "heldout" for p in a)
    train = jax.device_get(plants.sample(jax.random.PRNGKey(3), 400, "train"))
    train = [{k: float(v[i]) for k, v in train.items()} for i in range(400)]
    assert all(plants.split_of(p) == "train" for p in train)
    for name, rng in plants.RANGES.items():
        lo, hi = rng.low, rng.high
        assert all(lo <= p[name] <= hi for p in a + train), name


def test_every_method_has_a_row_for_every_plant_and_print(result, tiny):
    cfg, _, d = tiny
    rows = result["rows"]
    for r in rows:
        assert all(k in r for k in REQUIRED)
        assert r["split"] == "heldout"
        if not r["diverged"]:
            assert np.isfinite([r["dev_mean_mm"], r["dev_max_mm"], r["reward_mean"], r["reward_final"]]).all()
    want = set(evaluate.METHODS) | {"ddpg_noise_free", "headroom"}
    assert {r["method"] for r in rows} == want
    for m in want:
        got = {(r["plant"], r["print"]) for r in rows if r["method"] == m}
        assert got == {(p, k) for p in range(cfg.plants) for k in range(1, cfg.prints + 1)}, m
    saved = evaluate.read_results(d / "eval" / "results.json")
    assert saved["rows"] == [evaluate.json_row(r) for r in rows] and "machine" in saved and "command" in saved
    for a, b in zip(saved["rows"], rows):
        if b["dev_mean_mm"] is not None and np.isfinite(b["dev_mean_mm"]):
            np.testing.assert_allclose(a["dev_mean_mm"], b["dev_mean_mm"], rtol=1e-6)
    assert (d / "eval" / "settled_deviation.png").stat().st_size > 10_000
    assert set(saved["summary"]["tiny_line"]["methods"]) >= {"ilc", "ddpg_noise_free", "ddpg_ctx"}


def test_feedforward_repeats_and_the_headroom_is_not_worse(result):
    rows = result["rows"]
    for p in range(2):
        ff = [r["dev_mean_mm"] for r in rows if r["method"] == "feedforward" and r["plant"] == p]
        assert max(ff) - min(ff) < 1e-6
        head = [r["dev_mean_mm"] for r in rows if r["method"] == "headroom" and r["plant"] == p]
        assert min(head) <= ff[0] + 1e-6  # the search's population holds the feedforward plan


def test_batched_rows_equal_the_method_protocol(result, tiny, monkeypatch):
    cfg, csv, _ = tiny
    task = get_task(None, str(csv))
    env = evaluate.case_env(task, cfg)
    nominal = env.make_params(task.plant())
    vals, plas = evaluate.heldout(cfg.plants, nominal.pla)
    case = methods.Case(env, nominal)
    method = learners.as_method(lambda c: learners.ilc_learner(c))
    # the Printers protocol_rows makes (one per plant) and the records the method returns, for the
    # budget checks below (no further prints of their own)
    printers, records = [], []

    class RecordingPrinter(methods.Printer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            printers.append(self)

    def recording(case, printer, n_prints, key):
        records.append(method(case, printer, n_prints, key))
        return records[-1]

    monkeypatch.setattr(methods, "Printer", RecordingPrinter)
    kept = []  # the rows handed on after each plant (what a run stopped part-way has saved)
    rows = evaluate.protocol_rows("ilc_protocol", recording, case, "tiny_line", vals, plas,
                                  dataclasses.replace(cfg, seeds=1), on_plant=lambda part: kept.append(list(part)))
    assert [(r["plant"], r["print"]) for r in rows] == [(p, k) for p in range(cfg.plants) for k in range(1, cfg.prints + 1)]
    assert [len(k) for k in kept] == [cfg.prints * (p + 1) for p in range(cfg.plants)] and kept[-1] == rows
    got = np.array([r["dev_mean_mm"] for r in rows]).reshape(cfg.plants, cfg.prints)
    want = np.array([[r["dev_mean_mm"] for r in result["rows"] if r["method"] == "ilc" and r["plant"] == p]
                     for p in range(cfg.plants)])
    # the same print: equal up to float rounding (the batched program sums in another order)
    np.testing.assert_allclose(got[:, 0], want[:, 0], rtol=2e-3, atol=1e-4)
    # after a learning step: the traced errors of a strand sagging ~5 mm (plant 0) amplify that
    # rounding (measured 2.6 %); a method reading other data or plants differs by far more
    np.testing.assert_allclose(got[:, 1:], want[:, 1:], rtol=5e-2, atol=1e-4)
    ff = np.array([[r["dev_mean_mm"] for r in result["rows"] if r["method"] == "feedforward" and r["plant"] == p]
                   for p in range(cfg.plants)])
    assert np.all(np.abs(got[:, 1:] - ff[:, 1:]) > 0.1 * ff[:, 1:])  # and ILC's step moved the print
    # plant 0's printer (a budget of cfg.prints): the method used it all, and one more print is refused
    assert len(printers) == cfg.plants and len(records) == cfg.plants
    printer, recs = printers[0], records[0]
    assert printer.used == cfg.prints and len(recs) == cfg.prints
    chex.assert_shape(recs[0].trace_px, (256, 2))
    with pytest.raises(RuntimeError, match="budget"):
        printer(learners.policy_fn(env), learners.plan_params(env, jnp.zeros((3, 3)), env.action_scale))


def test_pretrained_policy_round_trips_and_is_checked(tiny, tmp_path):
    cfg, csv, _ = tiny
    pretrain_entry.main(["--tasks", "--curve-points", str(csv), "--plants", "2", "--rounds", "2",
                         "--prints-per-plant", "2", "--updates-per-round", "4", "--n-steps", "3", "--settle-s", "1",
                         "--correction-m", "0.002", "--max-correction-step-m", "0.002", "--v-min-frac", "0.9",
                         "--out", str(tmp_path / "pre")])
    summary = json.loads((tmp_path / "pre" / "pretrain.json").read_text())
    hist = summary["tasks"]["tiny_line"]["history"]
    assert [h["print_of_plant"] for h in hist] == [1, 2]
    task = get_task(None, str(csv))
    env = evaluate.case_env(task, cfg)
    state, meta = pretrain.load(tmp_path / "pre" / "tiny_line", env)
    assert meta["split"] == "train" and meta["plants"] == 2
    chex.assert_tree_all_finite(state.actor_params)
    other = evaluate.case_env(task, dataclasses.replace(cfg, n_steps=4))
    with pytest.raises(ValueError, match="another task"):
        pretrain.load(tmp_path / "pre" / "tiny_line", other)


@pytest.mark.parametrize("argv, flag", [(["--plants", "0"], "--plants"), (["--methods", "sac"], "--methods"),
                                        (["--headroom-pop", "2"], "--headroom-pop"),
                                        (["--correction-m", "-1"], "--correction-m"),
                                        (["--pretrained", "/no/such/dir"], "--pretrained")])
def test_bad_flags_are_refused_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(argv)
    assert e.value.code == 2 and flag in capsys.readouterr().err


@pytest.mark.parametrize("method", ["ilc", "ddpg_ctx"])
def test_experiment_entry_point_runs_the_method_with_the_noise_free_comparison(tiny, tmp_path, capsys, method):
    from experiments import common

    _, csv, _ = tiny
    common.main("straight_line", argv=["--curve-points", str(csv), "--method", method, "--episodes", "2", "--n-steps",
                                       "3", "--seeds", "1", "--out", str(tmp_path / "exp")])
    out = capsys.readouterr().out
    assert "noise-free, settled shape: feedforward" in out and f"{method} after 2 prints" in out
    m = json.loads((tmp_path / "exp" / "metrics.json").read_text())
    assert np.asarray(m["prints"]["dev_mean_mm"]).shape == (2, 1)
    assert m["feedforward_noise_free"]["dev_mean_mm"] > 0


def test_experiment_entry_point_trains_ddpg_and_compares_noise_free_prints(tiny, tmp_path, capsys):
    """The quick start's path (`--method ddpg`, the default): 2 seeds trained in one program, whose
    episode program (no exploration, no updates) then prints the seeds' noise-free policies and
    the feedforward; seed 0's row is its saved policy printed on its own by `rollout.rollout`,
    and the feedforward row that policy with its correction scale at 0. The GIFs of the first
    and the last episode are written beside the training and the figures (a thread)."""
    from experiments import common
    from fp_jax.task import rollout

    _, csv, _ = tiny
    # one update per step, not 16: the 6 transitions per seed of 2 episodes of 3 moves stay below the
    # buffer's warmup (16), so no update runs either way, but the vmapped seeds compute every masked
    # update of the static maximum; the prints and metrics are the same
    argv = ["--curve-points", str(csv), "--episodes", "2", "--n-steps", "3", "--seeds", "2",
            "--hyper.updates-per-step", "1", "--out", str(tmp_path / "exp")]
    common.main("straight_line", argv=argv)
    from PIL import Image

    for e in (1, 2):  # seed 0's first and last print, through the settle
        with Image.open(tmp_path / "exp" / f"print_episode_{e}.gif") as gif:
            assert gif.n_frames > 10 and gif.size == (200, 200)
    out = capsys.readouterr().out
    assert "noise-free, settled shape: feedforward" in out and "learned policy" in out
    m = json.loads((tmp_path / "exp" / "metrics.json").read_text())
    learned, ff = m["learned_policy_noise_free"], m["feedforward_noise_free"]
    assert np.asarray(learned["dev_mean_mm"]).shape == (2,) and np.all(np.isfinite(learned["dev_mean_mm"]))
    assert np.asarray(m["episode_reward_mean"]).shape == (2, 2)
    from fp_jax.hardware import loop
    from fp_jax.learn import ddpg, train

    cfg = common.ExperimentConfig(task="straight_line", curve_points=str(csv), n_steps=3)
    _, env, params = common.build(cfg.check())
    template = ddpg.init(jax.random.PRNGKey(1), env.obs_dim, env.act_dim, cfg.hyper, train.TrainConfig().net,
                         env.action_scale)
    seed0 = loop.load_policy((tmp_path / "exp" / "policy").resolve(), template)
    print_of = jax.jit(lambda d: rollout.rollout(env, params, train.greedy_policy(env, d)))
    # seed 0's saved policy printed on its own, and with the correction scale at 0 (the feedforward)
    for row, d in (({k: v[0] for k, v in learned.items()}, seed0),
                   (ff, seed0.replace(action_scale=jnp.zeros_like(seed0.action_scale)))):
        s, tr = print_of(d)
        dev_mean, dev_max = rollout.settled_deviation(env, s)
        np.testing.assert_allclose(row["dev_mean_mm"], 1e3 * float(dev_mean), rtol=1e-4)
        np.testing.assert_allclose(row["dev_max_mm"], 1e3 * float(dev_max), rtol=1e-4)
        np.testing.assert_allclose(row["reward_mean"], float(np.mean(tr.corr)), rtol=1e-4)
        np.testing.assert_allclose(row["final_reward"], float(tr.corr[-1]), rtol=1e-4)
    assert learned["dev_mean_mm"][0] != ff["dev_mean_mm"]  # two trained episodes moved the policy
    assert (tmp_path / "exp" / "policy").is_dir() and (tmp_path / "exp" / "reward_curve.png").is_file()


def test_runs_over_other_tasks_merge_into_one_results_file(result, tiny, tmp_path):
    cfg, _, d = tiny
    f = str(d / "eval" / "results.json")
    merged = evaluate.run(dataclasses.replace(cfg, merge=(f, f), out=str(tmp_path / "merged")))
    assert len(merged["rows"]) == 2 * len(result["rows"])
    saved = json.loads((tmp_path / "merged" / "results.json").read_text())
    assert saved["merged_from"] == [f, f] and "tiny_line" in saved["summary"]
    assert (tmp_path / "merged" / "settled_deviation.png").is_file()


def test_a_widened_action_space_stays_within_the_safety_layers_limits():
    """Slower moves (v_min_frac 0.4, a speed range of +-60 % of ve) for the semicircle: the env's
    clipped actions are what the rig's safety layer accepts; the env refuses limits it would not."""
    from fp_jax.hardware import safety
    from fp_jax.task.workspace import Workspace

    task = get_task("semicircle")
    cfg = evaluate.EvalConfig(v_min_frac=0.4, speed_correction=0.6)
    env = evaluate.case_env(task, cfg.check())
    nominal = env.make_params(task.plant())
    s = jax.jit(env.reset)(jax.random.PRNGKey(0), nominal)
    for c in ([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]):
        a, _ = jax.jit(env.clip_action)(s, env.feedforward(s) + env.action_scale * jnp.asarray(c))
        x, z, v = (float(u) for u in a)
        assert safety.check_move(env.workspace, x, z, v) == (x, z, v)
    assert float(a[2]) <= 1.5 * env.ve + 1e-6 and env.v_min_frac * env.ve >= Workspace().v_min_m_s
    slowest = jax.jit(env.clip_action)(s, env.feedforward(s) + env.action_scale * jnp.array([0.0, 0.0, -1.0]))[0]
    assert float(slowest[2]) == pytest.approx(0.4 * env.ve)
    with pytest.raises(ValueError, match="v_min"):
        task.env(v_min_frac=0.005)  # 0.065 mm/s: below the workspace's slowest move


def test_summary_ranks_a_failed_print_worst():
    """The per-print median is over every plant, a failed print (all seeds diverged) ranked worst,
    so it does not move with which plants happened to fail."""
    def row(plant, k, dev, diverged=False, seed=0):
        return {"method": "feedforward", "task": "t", "plant": plant, "seed": seed, "print": k,
                "dev_mean_mm": dev, "dev_max_mm": dev, "reward_mean": 0.5, "reward_final": 0.5, "diverged": diverged}
    rows = [row(0, 1, 9.0, diverged=True), row(1, 1, 1.0), row(2, 1, 2.0)]
    rows += [row(0, 2, 0.5), row(1, 2, 1.0), row(2, 2, 2.0, diverged=True)]
    ff = evaluate.summarise(rows, ["t"], n_plants=3, prints=2)["t"]["methods"]["feedforward"]
    assert ff["median_all_plants_by_print"] == [2.0, 1.0]  # [1, 2, worst] and [0.5, 1, worst]
    assert ff["failed_plants_by_print"] == [1, 1]
    rows4 = rows[:3] + [row(3, 1, 3.0, diverged=True)] + [r | {"print": 2} for r in rows[:3]] + [row(3, 2, 3.0, True)]
    ff4 = evaluate.summarise(rows4, ["t"], n_plants=4, prints=2)["t"]["methods"]["feedforward"]
    assert evaluate.finite_or_null(ff4["median_all_plants_by_print"]) == [None, None]  # the median plant failed


def test_a_pretraining_shorter_than_the_evaluation_is_named():
    """ddpg_ctx's context after print k comes from k prints of one plant: a policy pre-trained on
    fewer prints per plant than the evaluation makes is flagged, naming the flag that fixes it."""
    note = evaluate.context_coverage_note("line", {"prints_per_plant": 5}, prints=10)
    assert "print 6 of 10" in note and "--prints-per-plant 10" in note
    assert evaluate.context_coverage_note("line", {"prints_per_plant": 10}, prints=10) is None
    assert evaluate.context_coverage_note("line", {}, prints=10) is None
