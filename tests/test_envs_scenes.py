"""The three MJX tactile tasks end to end: experts, the evaluation harness, instability handling,
demonstrations on disk and pictures. MJX compiles for seconds per function here: few, small runs."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.envs import TASKS, demos, evaluate, experts, make, render
from fgcltp_jax.envs.base import ACTION_DIM


@pytest.fixture(scope="module")
def insert_env():
    return make("insert_tube")


@pytest.fixture(scope="module")
def insert_step(insert_env):
    return jax.jit(insert_env.step)


def test_make_rejects_unknown_task():
    with pytest.raises(ValueError, match="unknown task 'pour'"):
        make("pour")


def test_reset_gives_observations_of_the_documented_shapes(insert_env):
    state = jax.jit(insert_env.reset)(jax.random.key(0))
    obs = state.obs
    n = insert_env.profile.num_markers
    assert obs["tactile_markers"].shape == (2, n, 3)
    assert obs["tactile_wrench"].shape == (2, 6)
    assert obs["image"].shape == insert_env.task.camera.size
    assert obs["proprio"].shape == (ACTION_DIM,)
    assert float(obs["image"].min()) < 1.0  # the camera sees the scene
    # Both pads squeeze the tube: normal force into each sensor, the same on both.
    fz = np.asarray(obs["tactile_wrench"][:, 2])
    assert (fz < -1.0).all() and fz[0] == pytest.approx(fz[1], rel=1e-3)
    assert insert_env.instruction
    # The start pose without the physics is the reset's own action.
    np.testing.assert_array_equal(np.asarray(jax.jit(insert_env.initial_action)(jax.random.key(0))), np.asarray(state.action))


def test_nan_action_holds_and_exploded_state_is_caught(insert_env, insert_step):
    state = jax.jit(insert_env.reset)(jax.random.key(1))
    held = insert_step(state, jnp.full(ACTION_DIM, jnp.nan, jnp.float32))  # not weakly typed: the one compiled step
    assert not bool(held.unstable)
    assert np.allclose(held.action, state.action)
    # A zero 6D rotation names no rotation: it holds the last one (it used to become the identity).
    flat = insert_step(state, state.action.at[3:9].set(0.0))
    np.testing.assert_allclose(flat.data.mocap_quat, state.data.mocap_quat, atol=1e-6)
    broken = state.replace(data=state.data.replace(qvel=state.data.qvel.at[0].set(jnp.nan)))
    after = insert_step(broken, state.action)
    assert bool(after.unstable) and bool(after.done) and not bool(after.success)
    assert np.isfinite(np.asarray(after.obs["tactile_markers"])).all()


@pytest.mark.slow  # two 110-step rollout compiles; the experts' success over 1,024 seeds is in docs/results.md
def test_insert_expert_succeeds_and_needs_the_in_hand_offset(insert_env):
    seeds = range(6)
    expert = experts.expert_for(insert_env.task)
    ev = evaluate.evaluate(insert_env, expert, seeds, horizon=110)
    assert ev.success_rate >= 5 / 6, ev.summary()
    assert ev.unstable_seeds == []
    blind = evaluate.evaluate(insert_env, experts.Blind(expert), seeds, horizon=110)
    assert blind.success_rate < ev.success_rate, blind.summary()
    # Seeing the whole offset, the blind expert acts as the expert (the study's expert row, which so
    # shares the blind row's compiled rollout).
    seeing = evaluate.evaluate(insert_env, experts.Blind(expert, seen=jnp.ones(())), seeds, horizon=110)
    np.testing.assert_array_equal(seeing.success, ev.success)
    np.testing.assert_array_equal(seeing.steps, ev.steps)
    for name, values in ev.metrics.items():
        np.testing.assert_array_equal(seeing.metrics[name], values)
    lo, hi = ev.interval
    assert lo <= ev.success_rate <= hi


@pytest.mark.slow
@pytest.mark.parametrize("name", ["wipe_board", "handwriting"])
def test_board_experts_succeed(name):
    env = make(name)
    ev = evaluate.evaluate(env, experts.expert_for(env.task), range(3))
    assert ev.success_rate == 1.0, ev.summary()
    if name == "wipe_board":
        assert (ev.metrics["residual_cm2"] < 3.0).all()
        assert (ev.metrics["force_rms_error"] < 5.0).all()
    else:
        assert (ev.metrics["longest_gap"] < env.task.max_gap).all()


def test_demos_collect_resume_load_and_corruption(tmp_path):
    env = make("insert_tube", horizon=10)  # test_policy_runtime's scene: one compile of its programs serves both
    expert = experts.expert_for(env.task)
    root = tmp_path / "insert_tube"
    calls, compiled = [], []

    def on_compile(event, secs, fun_name="", **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(fun_name)

    jax.monitoring.register_event_duration_secs_listener(on_compile)
    try:
        demos.collect(env, expert, root, episodes=3, batch=2, progress=lambda d, t: calls.append(d))
        collected, compiled[:] = list(compiled), []
        # An evaluation with paths at the demonstrations' batch size, in an equal scene of another make call,
        # runs the collection's compiled program: nothing new compiles, and its paths are the demos' hands.
        ev = evaluate.evaluate(make("insert_tube", horizon=10), expert, [0, 1], paths=True)
    finally:
        jax.monitoring.unregister_event_duration_listener(on_compile)
    rollout = ("_scene_", "_policy_", "_recorded_scan")  # the host loop's programs (a CPU's default), the scan's
    assert any(part in name for name in collected for part in rollout), collected
    assert not any(part in name for name in compiled for part in rollout), compiled
    manifest, arrays = demos.load(root)
    np.testing.assert_array_equal(np.swapaxes(ev.paths[0], 0, 1), arrays["proprio"][:2, :, :3])
    assert ev.success.tolist() == manifest["success"][:2]
    assert manifest["task"] == "insert_tube" and len(manifest["seeds"]) == 3 and calls[-1] == 2
    assert arrays["tactile_markers"].shape == (3, 10, 2, env.profile.num_markers, 3)
    assert arrays["action"].shape == (3, 10, ACTION_DIM) and arrays["active"].all()
    # A rerun finds every chunk done and rewrites the same manifest.
    before = (root / "chunk_00000" / "action.npy").stat().st_mtime_ns
    demos.collect(env, expert, root, episodes=3, batch=2)
    assert (root / "chunk_00000" / "action.npy").stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="made with"):
        demos.collect(env, expert, root, episodes=4, batch=2)
    path = root / "chunk_00001" / "proprio.npy"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="chunk_00001.*proprio"):
        demos.load(root)
    (root / "manifest.json").write_text(json.dumps({"schema": "other"}))
    with pytest.raises(ValueError, match="schema"):
        demos.load(root)


@pytest.mark.slow
def test_trajectory_plot_and_video(tmp_path):
    env = make("insert_tube")
    keys = jax.vmap(jax.random.key)(jnp.arange(2, dtype=jnp.uint32))
    states, trace = jax.jit(lambda k: evaluate.rollout(env, experts.expert_for(env.task), k, horizon=8, record=True))(keys)
    pos = np.asarray(trace["obs"]["proprio"][..., :3])
    png = render.trajectory_plot({"expert": (pos, np.asarray(trace["active"]))}, tmp_path / "traj.png", "insert_tube")
    assert png.read_bytes()[:4] == b"\x89PNG"
    params = jax.tree.map(lambda x: np.asarray(x[0]), states.params)
    np.savez(tmp_path / "episode.npz", qpos=np.asarray(trace["qpos"][:, 0]), **params)
    # MuJoCo picks its GL back end when first imported: render in a fresh process with MUJOCO_GL=egl.
    script = (
        "import sys, numpy as np; from fgcltp_jax.envs import make, render; e = np.load(sys.argv[1]); "
        "p = {k: e[k] for k in e.files if k != 'qpos'}; "
        "render.video(make('insert_tube'), p, e['qpos'], sys.argv[2], size=(48, 64))"
    )
    gif = tmp_path / "roll.gif"
    env_vars = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path / "episode.npz"), str(gif)], env=env_vars, capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        if "OpenGL" in done.stderr or "EGL" in done.stderr or "GL" in done.stderr:
            pytest.skip(f"no OpenGL back end here: {done.stderr.strip().splitlines()[-1]}")
        raise AssertionError(done.stderr)
    assert gif.read_bytes()[:3] == b"GIF"


def test_every_task_has_an_expert():
    for name in TASKS:
        assert experts.expert_for(make(name).task) is not None
