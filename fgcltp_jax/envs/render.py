"""Pictures of rollouts: end-effector trajectories (expert vs policy, like the paper's Fig. 2b) and
short videos rendered with MuJoCo's own renderer.

MuJoCo picks its OpenGL back end from ``MUJOCO_GL``: ``egl`` renders off-screen on a GPU or with
Mesa's software EGL on a CPU, ``osmesa`` with Mesa's OSMesa, ``glfw`` needs a display. Set it before
``mujoco`` is first imported (``MUJOCO_GL=egl python -m ...``); ``video`` raises a clear error
when no back end works.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from fgcltp_jax.envs.base import TactileEnv
from fgcltp_jax.io_utils import atomic_path


def trajectory_plot(paths: dict[str, tuple[np.ndarray, np.ndarray]], out: str | Path, title: str = "") -> Path:
    """3D plot of hand trajectories: ``paths[label] = (positions (T, B, 3) m, active (T, B))``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(5.5, 5))
    ax = fig.add_subplot(projection="3d")
    for (label, (pos, active)), color in zip(paths.items(), ("tab:blue", "tab:orange", "tab:green", "tab:red")):
        for b in range(pos.shape[1]):
            keep = np.asarray(active[:, b], bool)
            p = np.asarray(pos[keep, b]) * 100
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, alpha=0.6, lw=1, label=label if b == 0 else None)
            if len(p):
                ax.scatter(*p[-1], color=color, s=8)
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_zlabel("z (cm)")
    ax.set_title(title)
    ax.legend(loc="upper left")
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    return out


def world_model(env: TactileEnv, params: dict) -> mujoco.MjModel:
    """A CPU MjModel with one world's randomised scene poses (rack, board) written in."""
    model = mujoco.MjModel.from_xml_string(env.xml())
    fields = env.task.model_fields(env, params)
    for name in ("body_pos", "body_quat"):
        if name in fields:
            getattr(model, name)[:] = np.asarray(fields[name])
    return model


def video(env: TactileEnv, params: dict, qpos: np.ndarray, out: str | Path, size=(240, 320), every: int = 2) -> Path:
    """A GIF of one world's recorded ``qpos`` (T, nq), seen from the scene's camera."""
    from PIL import Image

    model = world_model(env, params)
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, size[0], size[1])
    except Exception as e:  # noqa: BLE001 - every GL back end fails differently
        raise RuntimeError(f"MuJoCo could not open an OpenGL context ({e}); set MUJOCO_GL=egl or osmesa") from None
    frames = []
    for q in np.asarray(qpos)[::every]:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera="view")
        frames.append(Image.fromarray(renderer.render()))
    renderer.close()
    out = Path(out)
    with atomic_path(out) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 * every / env.config.control_hz), loop=0)
    return out
