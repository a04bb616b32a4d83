import os
import warnings

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from opal_jax.data import Dataset, detect_layout, infer_timeouts, load_dataset, window_starts, write_d4rl
from opal_jax.errors import DatasetError
from tests.data.layouts import (
    episode_arrays,
    sha256,
    write_d4rl_file,
    write_minari_dir,
    write_ogbench_npz,
)

LENGTHS, TERMS = [6, 9, 5], [False, True, False]


@pytest.fixture
def arrays():
    return episode_arrays(LENGTHS, TERMS)


def infos_for(n, rng=np.random.default_rng(1)):
    return {"goal": rng.normal(size=(n, 2)), "qpos": rng.normal(size=(n, 15)),
            "qvel": rng.normal(size=(n, 14))}


# ------------------------------------------------------------------ D4RL
def test_d4rl_file(tmp_path, arrays):
    infos = infos_for(20)
    path = write_d4rl_file(str(tmp_path / "antmaze.hdf5"), arrays, infos=infos)
    before = sha256(path)
    assert detect_layout(path) == "d4rl"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete file loads without any warning
        ds = load_dataset(path)
    assert sha256(path) == before
    assert ds.source == path and len(ds) == 20
    np.testing.assert_array_equal(ds.episode_ends, [6, 15, 20])
    np.testing.assert_array_equal(ds.terminals, arrays["terminals"])
    np.testing.assert_allclose(ds.observations, arrays["observations"])
    assert sorted(ds.infos) == ["goal", "qpos", "qvel"] and ds.infos["qpos"].shape == (20, 15)
    np.testing.assert_allclose(ds.infos["goal"], infos["goal"].astype(np.float32))
    assert ds.next_observations is None


def test_d4rl_without_timeouts_counter_rule(tmp_path):
    n = 35
    a = episode_arrays([n], [False])
    a["terminals"][:] = False
    a["terminals"][13] = True
    path = write_d4rl_file(str(tmp_path / "old.hdf5"), a, drop=("timeouts",))
    with pytest.warns(UserWarning, match="qlearning_dataset.*max_episode_steps=10"):
        ds = load_dataset(path, max_episode_steps=10)
    # counter: ends at step 10; terminal at row 13 restarts it; then every 10 steps; final row
    np.testing.assert_array_equal(ds.episode_ends, [10, 14, 24, 34, 35])
    assert ds.terminals.sum() == 1 and ds.terminals[13]
    with pytest.warns(UserWarning):
        assert load_dataset(path).num_episodes == 2  # default 1000 steps: only the terminal splits


def test_d4rl_without_timeouts_uses_next_obs_and_xy_jumps(tmp_path):
    a = episode_arrays([8, 7], [False, False])
    nxt = np.concatenate([a["observations"][1:], a["observations"][-1:]])
    nxt[7] += 50.0  # the recorded successor of row 7 is not row 8: a reset happened
    a["next_observations"] = nxt
    path = write_d4rl_file(str(tmp_path / "nxt.hdf5"), a, drop=("timeouts",))
    with pytest.warns(UserWarning, match=r"next_observations\[i\] != observations\[i\+1\]: 1 ends"):
        ds = load_dataset(path)
    np.testing.assert_array_equal(ds.episode_ends, [8, 15])
    np.testing.assert_allclose(ds.next_observations, nxt)
    b = episode_arrays([8, 7], [False, False])
    b["observations"][:, :2] = np.arange(15)[:, None] * 0.1  # smooth xy walk ...
    b["observations"][8:, :2] += 20.0  # ... then a reset far away
    path = write_d4rl_file(str(tmp_path / "jump.hdf5"), b, drop=("timeouts",))
    with pytest.warns(UserWarning, match=r"xy jump > 2.0: 1 ends"):
        ds = load_dataset(path, obs_jump_threshold=2.0)
    np.testing.assert_array_equal(ds.episode_ends, [8, 15])


def test_read_metadata_gives_the_scalar_entries_of_a_d4rl_file(tmp_path, arrays):
    from opal_jax.data.loaders import read_metadata

    ds = Dataset.from_arrays(**arrays, action_low=-1.0, action_high=1.0, source="mem")
    path = write_d4rl(ds, str(tmp_path / "gen.hdf5"), metadata={"integrator": "RK4", "seed": 3,
                                                                 "eval_goal": np.array([1.0, 2.0])})
    meta = read_metadata(path)
    assert meta["integrator"] == "RK4" and meta["seed"] == 3
    assert "eval_goal" not in meta and "action_low" not in meta  # arrays are not scalar entries
    assert read_metadata(write_d4rl_file(str(tmp_path / "other.hdf5"), arrays)) == {"algorithm": "test-policy"}
    assert read_metadata(write_d4rl_file(str(tmp_path / "bare.hdf5"), arrays, metadata=False)) == {}
    np.savez(tmp_path / "x.npz", **arrays)
    assert read_metadata(str(tmp_path / "x.npz")) == {} and read_metadata(str(tmp_path / "missing.hdf5")) == {}


def test_write_d4rl_round_trip_and_layout(tmp_path, arrays):
    infos = infos_for(20)
    infos["step"] = np.arange(20, dtype=np.int64)
    ds = Dataset.from_arrays(**arrays, infos=infos, next_observations=arrays["observations"] + 1,
                             action_low=-1.0, action_high=1.0, source="mem")
    path = write_d4rl(ds, str(tmp_path / "out" / "gen.hdf5"), metadata={"algorithm": "diverse", "seed": 3})
    with h5py.File(path, "r") as f:  # what any D4RL reader sees
        keys = set()
        f.visit(keys.add)
        assert {"observations", "actions", "rewards", "terminals", "timeouts", "next_observations",
                "infos/goal", "infos/qpos", "infos/qvel", "infos/step", "metadata/algorithm"} <= keys
        assert f["observations"].dtype == np.float32 and f["rewards"].dtype == np.float32
        assert f["terminals"].dtype == np.bool_ and f["timeouts"].dtype == np.bool_
        assert f["infos/goal"].dtype == np.float32 and f["infos/step"].dtype == np.int64
        assert f["observations"].compression == "gzip"
        assert f["metadata/algorithm"][()].decode() == "diverse"
        np.testing.assert_array_equal(np.flatnonzero(f["timeouts"][()]), [5, 19])
    back = load_dataset(path)
    for field in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations",
                  "action_low", "action_high"):
        np.testing.assert_array_equal(getattr(back, field), getattr(ds, field), err_msg=field)
    for k in infos:
        np.testing.assert_allclose(back.infos[k], ds.infos[k], rtol=1e-6)
    # rewriting replaces the file whole
    write_d4rl(ds.select_episodes([0]), path)
    assert len(load_dataset(path)) == 6
    assert not [p for p in os.listdir(tmp_path / "out") if p.startswith(".tmp")]


# ------------------------------------------------------------------ Minari
def _minari_episodes(rng, lengths, flags, dict_obs):
    eps = []
    for e, (t, (term, trunc)) in enumerate(zip(lengths, flags, strict=True)):
        full = rng.normal(size=(t + 1, 4)).astype(np.float32)
        full[:, 0] = e
        full[:, 1] = np.arange(t + 1)
        if dict_obs:  # gymnasium-robotics order: observation, achieved_goal, desired_goal
            obs = {"observation": full, "achieved_goal": full[:, :2] + 100, "desired_goal": full[:, 2:] + 200}
        else:
            obs = full
        eps.append({"observations": obs, "actions": rng.uniform(-1, 1, size=(t, 2)).astype(np.float32),
                    "rewards": rng.normal(size=t), "terminations": np.eye(t, dtype=bool)[-1] & term,
                    "truncations": np.eye(t, dtype=bool)[-1] & trunc,
                    "infos": {"success": np.arange(t + 1) % 2 == 0,
                              "qpos": np.repeat(np.arange(t + 1.0)[:, None], 3, axis=1)}})
    return eps


@pytest.mark.parametrize("dict_obs", [False, True])
def test_minari_dir(tmp_path, dict_obs):
    rng = np.random.default_rng(0)
    # episode 2 stops with neither flag set (recording ended): still an episode end
    flags = [(True, False), (False, True), (False, False)]
    eps = _minari_episodes(rng, [5, 7, 4], flags, dict_obs)
    root = write_minari_dir(str(tmp_path / "pointmaze-v0"), eps, dict_obs=dict_obs)
    before = sha256(root)
    assert detect_layout(root) == "minari"
    ds = load_dataset(root)
    assert sha256(root) == before
    np.testing.assert_array_equal(ds.episode_ends, [5, 12, 16])
    np.testing.assert_array_equal(np.flatnonzero(ds.terminals), [4])
    np.testing.assert_array_equal(np.flatnonzero(ds.timeouts), [11, 15])
    for e, ep in enumerate(eps):
        s, t = ds.episode_starts[e], ds.episode_ends[e]
        full = ep["observations"]["observation"] if dict_obs else ep["observations"]
        if dict_obs:  # sorted keys: achieved_goal (2), desired_goal (2), observation (4)
            assert ds.obs_dim == 8
            want = np.concatenate([full[:, :2] + 100, full[:, 2:] + 200, full], axis=1)
        else:
            want = full
        np.testing.assert_allclose(ds.observations[s:t], want[:-1])  # rows 0..T-1
        np.testing.assert_allclose(ds.next_observations[s:t], want[1:])  # rows 1..T
        np.testing.assert_allclose(ds.actions[s:t], ep["actions"])
        np.testing.assert_allclose(ds.infos["qpos"][s:t, 0], np.arange(t - s))  # info i <-> obs i
    np.testing.assert_array_equal(ds.action_low, [-1, -1])
    # the main_data.hdf5 file itself is accepted too
    ds2 = load_dataset(os.path.join(root, "data", "main_data.hdf5"))
    np.testing.assert_array_equal(ds2.observations, ds.observations)


def test_minari_infos_with_t_rows_and_bounds_check(tmp_path):
    rng = np.random.default_rng(0)
    eps = _minari_episodes(rng, [5, 6], [(False, True), (False, True)], dict_obs=False)
    eps[1]["actions"][3, 0] = 1.7
    root = write_minari_dir(str(tmp_path / "m"), eps, infos_rows_plus_one=False)
    with pytest.raises(DatasetError, match="outside the declared bounds") as e:
        load_dataset(root)
    assert e.value.field == "actions" and e.value.index == 8 and "main_data.hdf5" in str(e.value)
    ds = load_dataset(root, action_low=-2.0, action_high=2.0)
    np.testing.assert_allclose(ds.infos["qpos"][:5, 0], np.arange(1, 6))  # stored from step 1


def test_minari_bad_episode(tmp_path):
    rng = np.random.default_rng(0)
    eps = _minari_episodes(rng, [5, 6], [(False, True), (False, True)], dict_obs=False)
    eps[1]["observations"] = eps[1]["observations"][:-1]  # T rows instead of T+1
    root = write_minari_dir(str(tmp_path / "m"), eps)
    with pytest.raises(DatasetError, match="one more than actions") as e:
        load_dataset(root)
    assert "episode_1" in str(e.value) and e.value.field == "observations"
    with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "a") as f:
        del f["episode_0/truncations"]
    with pytest.raises(DatasetError, match="missing key") as e:
        load_dataset(root)
    assert e.value.field == "truncations" and "episode_0" in str(e.value)


# ------------------------------------------------------------------ OGBench and plain npz
def test_ogbench_npz_matches_ogbench_regular_loading(tmp_path):
    path, raw = write_ogbench_npz(str(tmp_path / "antmaze-navigate.npz"), [4, 6, 3])
    before = sha256(path)
    assert detect_layout(path) == "ogbench"
    with pytest.warns(UserWarning, match="no rewards"):
        ds = load_dataset(path)
    assert sha256(path) == before
    # OGBench's own load_dataset(compact_dataset=False) on this file, written out by hand
    keep = raw["terminals"] == 0
    np.testing.assert_array_equal(ds.observations, raw["observations"][keep])
    np.testing.assert_array_equal(ds.next_observations, raw["observations"][np.r_[False, keep[:-1]]])
    np.testing.assert_array_equal(ds.actions, raw["actions"][keep])
    np.testing.assert_array_equal(ds.episode_lengths, [4, 6, 3])
    assert not ds.terminals.any() and ds.timeouts.sum() == 3  # trajectory ends are time-outs
    np.testing.assert_array_equal(ds.next_observations[ds.episode_ends - 1, 1], [4, 6, 3])
    np.testing.assert_array_equal(ds.infos["qpos"], raw["qpos"][keep])
    assert ds.rewards.sum() == 0


def test_ogbench_file_cut_mid_trajectory(tmp_path):
    _, raw = write_ogbench_npz(str(tmp_path / "full.npz"), [4, 5])
    path = str(tmp_path / "cut.npz")
    np.savez(path, **{k: v[:-2] for k, v in raw.items()})  # drop trajectory 1's last two rows
    with pytest.warns(UserWarning):
        ds = load_dataset(path)
    np.testing.assert_array_equal(ds.episode_lengths, [4, 4])
    np.testing.assert_array_equal(ds.next_observations[:, 1], [1, 2, 3, 4, 1, 2, 3, 3])


def test_ogbench_masks_mark_real_terminals(tmp_path):
    lengths = [4, 3]
    masks = np.ones(9, np.float32)
    masks[3] = 0.0  # trajectory 0 really ended (its last transition, row 3)
    path, _ = write_ogbench_npz(str(tmp_path / "o.npz"), lengths, masks=masks)
    with pytest.warns(UserWarning):
        ds = load_dataset(path)
    np.testing.assert_array_equal(ds.terminals, [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(ds.timeouts, [0, 0, 0, 0, 0, 0, 1])


def test_plain_npz(tmp_path, arrays):
    path = str(tmp_path / "plain.npz")
    np.savez(path, **arrays, **{"infos/goal": np.ones((20, 2))})
    assert detect_layout(path) == "npz"
    ds = load_dataset(path)
    np.testing.assert_array_equal(ds.episode_ends, [6, 15, 20])
    assert ds.infos["goal"].shape == (20, 2)
    assert window_starts(ds, 5).size == 2 + 5 + 1


# ------------------------------------------------------------------ bad files
def test_unknown_layout(tmp_path):
    p = tmp_path / "data.csv"
    p.write_text("1,2,3\n")
    with pytest.raises(DatasetError, match="unknown dataset layout") as e:
        load_dataset(str(p))
    assert str(p) in str(e.value)
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        load_dataset(str(tmp_path))
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset(str(tmp_path / "missing.hdf5"))
    with pytest.raises(DatasetError, match="unknown layout 'rlds'"):
        load_dataset(str(p), layout="rlds")
    bad = tmp_path / "broken.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(DatasetError, match="cannot open as HDF5"):
        load_dataset(str(bad), layout="d4rl")
    with pytest.raises(DatasetError, match="cannot open as HDF5"):
        load_dataset(str(bad))
    bad_npz = tmp_path / "broken.npz"
    bad_npz.write_bytes(b"PK not a zip")
    with pytest.raises(DatasetError, match="cannot open as .npz"):
        load_dataset(str(bad_npz))


@pytest.mark.parametrize("case,field,index", [
    ("missing", "actions", None),
    ("short_rewards", "rewards", 17),
    ("string_obs", "observations", None),
    ("nan_obs", "observations", 11),
    ("inf_actions", "actions", 2),
    ("obs_1d", "observations", None),
    ("empty", "observations", None),
])
def test_bad_d4rl_files(tmp_path, arrays, case, field, index):
    drop, over = (), {}
    if case == "missing":
        drop = ("actions",)
    elif case == "short_rewards":
        over = {"rewards": arrays["rewards"][:17]}
    elif case == "string_obs":
        over = {"observations": np.array([["x"] * 3] * 20)}
    elif case == "nan_obs":
        o = arrays["observations"].copy()
        o[11, 2] = np.nan
        over = {"observations": o}
    elif case == "inf_actions":
        a = arrays["actions"].copy()
        a[2, 0] = np.inf
        over = {"actions": a}
    elif case == "obs_1d":
        over = {"observations": arrays["observations"][:, 0]}
    elif case == "empty":
        over = {k: v[:0] for k, v in arrays.items()}
    path = write_d4rl_file(str(tmp_path / f"{case}.hdf5"), arrays, drop=drop, overrides=over)
    before = sha256(path)
    with pytest.raises(DatasetError) as e:
        load_dataset(path)
    assert sha256(path) == before
    msg = str(e.value)
    assert path in msg and f"field '{field}'" in msg, msg
    assert e.value.field == field and e.value.index == index
    if index is not None:
        assert f"index {index}" in msg


def test_bad_npz_and_ogbench(tmp_path, arrays):
    p = str(tmp_path / "no_flags.npz")
    np.savez(p, observations=arrays["observations"], actions=arrays["actions"], rewards=arrays["rewards"])
    with pytest.raises(DatasetError, match="missing key") as e:
        load_dataset(p)
    assert e.value.field == "terminals"
    p = str(tmp_path / "objects.npz")
    np.savez(p, observations=np.array([{"x": 1}] * 20, dtype=object), actions=arrays["actions"],
             rewards=arrays["rewards"], terminals=arrays["terminals"])
    before = sha256(p)
    with pytest.raises(DatasetError, match="wrong dtype") as e:
        load_dataset(p)
    assert e.value.field == "observations" and sha256(p) == before
    p = str(tmp_path / "og.npz")
    np.savez(p, observations=np.zeros((5, 3)), actions=np.zeros((4, 2)), terminals=np.zeros(5))
    with pytest.raises(DatasetError, match="does not match") as e:
        load_dataset(p)
    assert e.value.field == "actions"


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 120), max_steps=st.integers(1, 30), term_rows=st.sets(st.integers(0, 119)))
def test_infer_timeouts_equals_a_step_counter_loop(n, max_steps, term_rows):
    terminals = np.zeros(n, bool)
    terminals[[r for r in term_rows if r < n]] = True
    want, step = np.zeros(n, bool), 0
    for i in range(n):  # the rule written as the loop D4RL uses (counter restarted at 0)
        if terminals[i]:
            step = 0
        elif step == max_steps - 1:
            want[i], step = True, 0
        else:
            step += 1
    with pytest.warns(UserWarning):
        got = infer_timeouts({"observations": np.zeros((n, 3)), "terminals": terminals},
                             max_episode_steps=max_steps)
    np.testing.assert_array_equal(got, want)


def test_minari_real_tool_round_trip(tmp_path, monkeypatch):
    """With minari installed (not a project dependency): a dataset recorded by minari's own
    DataCollector loads with the same arrays minari's reader returns."""
    minari = pytest.importorskip("minari")
    import gymnasium as gym

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=20), record_infos=True)
    for ep in range(3):
        env.reset(seed=ep)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            done = term or trunc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mds = env.create_dataset(dataset_id="test/pendulum-v0", algorithm_name="random")
    ds = load_dataset(str(tmp_path / "test" / "pendulum-v0"))
    eps = list(mds.iterate_episodes())
    np.testing.assert_allclose(ds.observations, np.concatenate([e.observations[:-1] for e in eps]))
    np.testing.assert_allclose(ds.next_observations, np.concatenate([e.observations[1:] for e in eps]))
    np.testing.assert_allclose(ds.actions, np.concatenate([e.actions for e in eps]))
    np.testing.assert_allclose(ds.rewards, np.concatenate([e.rewards for e in eps]), rtol=1e-6)
    np.testing.assert_array_equal(ds.timeouts, np.concatenate([e.truncations for e in eps]))
    np.testing.assert_array_equal(ds.action_low, [-2.0])
