import dataclasses
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.errors import CheckpointError, ConfigError
from opal_jax.train.logging import read_csv
from opal_jax.train.loop import TrainConfig, check_settings, make_chunk_fn, saved_steps, train, unstack
from tests.train import toy_learner as toy

CFG = TrainConfig(num_steps=200, log_every=50, progress=False)


def test_learns_known_answer():
    data, w_true = toy.make_data()
    res = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0])
    np.testing.assert_allclose(res.state.w[0], w_true, atol=0.05)
    losses = [r["loss"] for r in res.history]
    assert losses[-1] < losses[0] / 10


def test_steps_round_up_to_whole_chunks_with_a_warning():
    data, _ = toy.make_data()
    with pytest.warns(UserWarning, match="60 steps in all"):
        res = train(toy.init_fn, toy.step_fn, data, dataclasses.replace(CFG, num_steps=55, log_every=20), seeds=[0])
    assert res.steps_done == 60 and [r["step"] for r in res.history] == [20, 40, 60]


def test_seed_in_sweep_equals_solo_run():
    data, _ = toy.make_data()
    sweep = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 1, 2, 3])
    solo = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[2])
    np.testing.assert_allclose(sweep.state.w[2], solo.state.w[0], rtol=1e-6, atol=1e-6)
    assert not np.allclose(sweep.state.w[0], sweep.state.w[1])  # seeds really differ


def test_hparam_rows_are_vmapped():
    data, _ = toy.make_data()
    hp = {"lr": jnp.asarray([0.0, 0.05])}
    res = train(toy.init_with_hparams, toy.step_fn, data, CFG, seeds=[0, 1], hparams=hp)
    init_w1 = toy.init_fn(jax.random.fold_in(jax.random.PRNGKey(0), 0)).w
    np.testing.assert_allclose(res.state.w[0], init_w1, atol=1e-7)  # lr 0 leaves w unchanged
    last = {r["run"]: r["loss"] for r in res.history}
    assert last[0] > 10 * last[1]  # the lr-0 run did not learn, the lr-0.05 run did
    with pytest.raises(ConfigError):
        train(toy.init_with_hparams, toy.step_fn, data, CFG, seeds=[0, 1, 2], hparams=hp)


def test_compiles_once_and_a_second_train_reuses_the_compiled_chunk():
    data, _ = toy.make_data()
    make_chunk_fn.cache_clear()  # other tests in this process may have traced toy.step_fn already
    toy.TRACES["step"] = 0
    cfg = TrainConfig(num_steps=500, log_every=50, progress=False)
    first = train(toy.init_fn, toy.step_fn, data, cfg, seeds=[0, 1])
    assert toy.TRACES["step"] == 1  # 10 chunks, one trace
    again = train(toy.init_fn, toy.step_fn, data, cfg, seeds=[0, 1])  # the same step_fn: memoised jit
    assert toy.TRACES["step"] == 1
    np.testing.assert_array_equal(np.asarray(again.state.w), np.asarray(first.state.w))
    train(toy.init_fn, toy.step_fn, data, TrainConfig(num_steps=100, log_every=25, progress=False), seeds=[0, 1])
    assert toy.TRACES["step"] == 2  # another chunk length is another program


def test_settle_gives_a_fresh_state_the_signature_of_a_restored_one():
    from opal_jax.train.loop import settle

    fresh = {"lr": jax.vmap(lambda i: 0.5 + 0 * i)(jnp.arange(2)), "w": jnp.ones(3), "n": np.int32(4)}
    assert fresh["lr"].aval.weak_type and not fresh["w"].committed
    out = settle(fresh)
    assert not out["lr"].aval.weak_type and out["lr"].dtype == jnp.float32
    assert out["lr"].committed and out["w"].committed
    np.testing.assert_array_equal(np.asarray(out["lr"]), [0.5, 0.5])
    assert out["n"] is fresh["n"]  # not a jax array: left alone


def test_a_fresh_and_a_restored_state_share_one_compiled_chunk(tmp_path, caplog):
    """settle() in train: the first chunk of a fresh run, its later chunks and a resumed run's
    chunks all run one compiled program (a jit compiles again for a weak type or for an
    uncommitted array where a committed one was, which is what a restore gives)."""
    data, _ = toy.make_data()
    make_chunk_fn.cache_clear()
    run_dir = str(tmp_path / "run")

    def compiles():
        return sum("Compiling jit(chunk)" in r.getMessage() for r in caplog.records)

    with caplog.at_level("WARNING"), jax.log_compiles():
        train(toy.init_fn, toy.step_fn, data, TrainConfig(num_steps=60, log_every=30, progress=False),
              seeds=[0, 1], run_dir=run_dir)
        assert compiles() == 1
        res = train(toy.init_fn, toy.step_fn, data, TrainConfig(num_steps=90, log_every=30, progress=False),
                    seeds=[0, 1], run_dir=run_dir)
    assert res.resumed_from == 60 and compiles() == 1


def test_resume_equals_uninterrupted(tmp_path):
    data, _ = toy.make_data()
    full = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 1])
    run_dir = str(tmp_path / "run")
    first = train(toy.init_fn, toy.step_fn, data,
                  TrainConfig(num_steps=100, log_every=50, progress=False), seeds=[0, 1], run_dir=run_dir)
    assert first.resumed_from == 0
    second = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 1], run_dir=run_dir)
    assert second.resumed_from == 100
    np.testing.assert_array_equal(np.asarray(second.state.w), np.asarray(full.state.w))
    assert saved_steps(run_dir)[-1] == 200 and saved_steps(str(tmp_path / "none")) == []
    os.makedirs(os.path.join(run_dir, "checkpoints", "250.orbax-checkpoint-tmp-1"))  # a save cut mid-way
    assert saved_steps(run_dir)[-1] == 200
    rows = read_csv(os.path.join(run_dir, "train.csv"))
    assert [r["step"] for r in rows if r["run"] == 0] == [50, 100, 150, 200]
    with pytest.raises(CheckpointError):
        train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 5], run_dir=run_dir)


def test_eval_fn_and_nan_detection():
    data, _ = toy.make_data()
    calls = []

    def eval_fn(state, step):
        calls.append(step)
        return {"w0": state.w[:, 0]}

    res = train(toy.init_fn, toy.step_fn, data,
                TrainConfig(num_steps=200, log_every=50, eval_every=100, progress=False),
                seeds=[0, 1], eval_fn=eval_fn)
    assert calls == [100, 200]
    assert sum("eval/w0" in r for r in res.history) == 4
    bad = {"x": data["x"], "y": data["y"].at[0].set(jnp.nan)}
    with pytest.raises(FloatingPointError, match="loss"):
        train(toy.init_fn, toy.step_fn, bad, TrainConfig(num_steps=10_000, log_every=500, progress=False))


def test_time_limit_stops_checkpoints_evaluates_and_resumes(tmp_path):
    data, _ = toy.make_data()
    full = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 1])
    calls = []

    def eval_fn(state, step):
        calls.append(step)
        return {"w0": state.w[:, 0]}

    run_dir = str(tmp_path / "run")
    # a budget already spent after the first chunk: stop at step 50, evaluate once there, checkpoint
    cut = train(toy.init_fn, toy.step_fn, data, dataclasses.replace(CFG, time_limit_s=1e-9, eval_every=100),
                seeds=[0, 1], run_dir=run_dir, eval_fn=eval_fn)
    assert cut.steps_done == 50 and calls == [50]
    rest = train(toy.init_fn, toy.step_fn, data, dataclasses.replace(CFG, eval_every=100),
                 seeds=[0, 1], run_dir=run_dir, eval_fn=eval_fn)
    assert rest.resumed_from == 50 and rest.steps_done == 200 and calls == [50, 100, 200]
    np.testing.assert_array_equal(np.asarray(rest.state.w), np.asarray(full.state.w))
    again = train(toy.init_fn, toy.step_fn, data, dataclasses.replace(CFG, eval_every=100),
                  seeds=[0, 1], run_dir=run_dir, eval_fn=eval_fn)  # finished: evaluates, trains nothing
    assert again.steps_done == 200 and calls[-1] == 200 and any("eval/w0" in r for r in again.history)
    logged = [(r["step"], r["run"]) for r in read_csv(os.path.join(run_dir, "train_eval.csv"))]
    assert logged == [(s, r) for s in (50, 100, 200) for r in (0, 1)]  # no step logged twice
    roomy = train(toy.init_fn, toy.step_fn, data, dataclasses.replace(CFG, time_limit_s=1e6), seeds=[0, 1])
    assert roomy.steps_done == 200
    with pytest.raises(ConfigError):
        TrainConfig(num_steps=10, time_limit_s=-1)


def test_checkpoint_keeps_zero_size_leaves(tmp_path):
    """Orbax refuses zero-size arrays (MJX's `data.act` without actuator state is (n, 0)): they
    round-trip through the restore template, every other leaf through the checkpoint."""
    from opal_jax.train.loop import Checkpointer

    state = {"w": jnp.arange(6.0).reshape(2, 3), "act": jnp.zeros((2, 0)), "k": {"n": jnp.array([3, 4])}}
    ckpt = Checkpointer(str(tmp_path / "checkpoints"))
    ckpt.save(7, state)
    like = jax.tree.map(jnp.zeros_like, state)
    back = ckpt.restore(ckpt.latest_step(), like)
    ckpt.close()
    assert jax.tree.structure(back) == jax.tree.structure(state)
    np.testing.assert_array_equal(back["w"], state["w"])
    np.testing.assert_array_equal(back["k"]["n"], [3, 4])
    assert back["act"].shape == (2, 0)


def test_check_settings_records_the_first_call_and_refuses_other_settings(tmp_path):
    run_dir = str(tmp_path / "run")
    check_settings(run_dir, {"lr": 0.001, "hidden": (64, 64)}, name="s.json")
    check_settings(run_dir, {"lr": 0.001, "hidden": (64, 64)}, name="s.json")  # same: resumes
    with pytest.raises(ConfigError, match=r"lr: 0\.001 there, 0\.01 now.*new: None there, 1 now\); try X"):
        check_settings(run_dir, {"lr": 0.01, "hidden": [64, 64], "new": 1}, name="s.json", hint="try X")


def test_a_metric_that_appears_in_a_later_call_widens_the_csv_header(tmp_path):
    """MetricsLogger appends to one CSV across calls; a column that is new in a later call (a run
    evaluated with --eval-policy sample after mode evaluations) gets a header cell, the old rows
    stay, blank in it."""
    from opal_jax.train.logging import MetricsLogger

    log = MetricsLogger(str(tmp_path), "m")
    log.write([{"step": 10, "run": 0, "eval/success": 0.5}])
    log.close()
    log = MetricsLogger(str(tmp_path), "m", truncate_after=10)
    log.write([{"step": 20, "run": 0, "eval/success_sampled": 0.25}, {"step": 30, "run": 0, "eval/success": 1.0}])
    log.close()
    path = tmp_path / "m_eval.csv"
    assert path.read_text().splitlines()[0] == "step,run,eval/success,eval/success_sampled"
    assert read_csv(str(path)) == [{"step": 10, "run": 0, "eval/success": 0.5},
                                   {"step": 20, "run": 0, "eval/success_sampled": 0.25},
                                   {"step": 30, "run": 0, "eval/success": 1.0}]


def test_thin_csv_keeps_every_kth_step_and_the_last_for_each_run(tmp_path):
    from opal_jax.train.logging import thin_csv

    src = tmp_path / "m.csv"
    src.write_text("step,run,loss\n" + "".join(f"{s},{r},{s + r}\n" for s in range(1000, 8001, 1000) for r in (0, 1))
                   + "8500,0,1\n8500,1,2\n")
    kept = thin_csv(str(src), str(tmp_path / "out" / "m_every3k.csv"), 3000)
    assert [(int(r["step"]), int(r["run"])) for r in kept] == [(3000, 0), (3000, 1), (6000, 0), (6000, 1),
                                                                (8500, 0), (8500, 1)]
    assert read_csv(str(tmp_path / "out" / "m_every3k.csv"))[0] == {"step": 3000, "run": 0, "loss": 3000}
    with pytest.raises(ValueError, match="every=0"):
        thin_csv(str(src), str(tmp_path / "x.csv"), 0)


def test_unstack():
    data, _ = toy.make_data()
    res = train(toy.init_fn, toy.step_fn, data, CFG, seeds=[0, 1])
    assert unstack(res.state, 1).w.shape == (3,)


KILL_SCRIPT = """
import sys, time
import jax
from opal_jax.train.loop import TrainConfig, train
from tests.train import toy_learner as toy
data, _ = toy.make_data()
slow = sys.argv[2] == "slow"
def step_fn(state, data, key):
    if slow:  # make each chunk take a while so the parent can kill mid-run
        jax.debug.callback(lambda: time.sleep(0.002))
    return toy.step_fn(state, data, key)
res = train(toy.init_fn, step_fn, data, TrainConfig(num_steps=2000, log_every=50, checkpoint_every=100,
            progress=False), seeds=[0, 1], run_dir=sys.argv[1])
import numpy as np
np.save(sys.argv[1] + "/final.npy", np.asarray(res.state.w))
"""


@pytest.mark.timeout(300)
def test_kill_minus_9_then_resume(tmp_path):
    run_dir = str(tmp_path / "killed")
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([sys.executable, str(script), run_dir, "slow"], env=env)
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    deadline = time.time() + 200
    while time.time() < deadline:
        done = [d for d in os.listdir(ckpt_dir) if d.isdigit()] if os.path.isdir(ckpt_dir) else []
        if len(done) >= 1 and int(max(done, key=int)) >= 200:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not os.path.exists(run_dir + "/final.npy"), "the run finished before it could be killed"
    subprocess.run([sys.executable, str(script), run_dir, "fast"], env=env, check=True)
    ref_dir = str(tmp_path / "ref")
    subprocess.run([sys.executable, str(script), ref_dir, "fast"], env=env, check=True)
    np.testing.assert_array_equal(np.load(run_dir + "/final.npy"), np.load(ref_dir + "/final.npy"))
