"""Pictures of one episode's home for people: the first RGB frame, its depth, a top-down map.

Used by `softnav show-home` and for the README, so a reader sees what the benchmark looks like.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from softnav.sim.benchmark import ensure_benchmark, load_episodes
from softnav.sim.env import make_env
from softnav.sim.mesh import export_glb

if TYPE_CHECKING:
    from softnav.config import Config


def show_episode(cfg: Config, data_dir: Path, split: str, index: int, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    ensure_benchmark(data_dir, cfg)
    episodes = load_episodes(data_dir, split)
    if not 0 <= index < len(episodes):
        raise ValueError(f"--index {index}: split '{split}' has episodes 0..{len(episodes) - 1}")
    episode = episodes[index]
    env = make_env(cfg.sim, data_dir)
    obs = env.reset(episode)
    assert env.scene is not None
    spec, nav = env.scene.spec, env.scene.nav
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    rgb_path = out_dir / "rgb.png"
    plt.imsave(rgb_path, obs["rgb"])
    written.append(rgb_path)
    depth_path = out_dir / "depth.png"
    plt.imsave(depth_path, obs["depth"][..., 0], cmap="viridis", vmin=0.0, vmax=cfg.sim.max_depth)
    written.append(depth_path)

    fig, ax = plt.subplots(figsize=(7, 7))
    lo_x, lo_z = nav.grid.origin_x, nav.grid.origin_z
    hi_x, hi_z = lo_x + nav.grid.cols * nav.grid.resolution, lo_z + nav.grid.rows * nav.grid.resolution
    ax.imshow(nav.navigable, cmap="gray", vmin=-0.8, vmax=1.0, origin="lower", extent=(lo_x, hi_x, lo_z, hi_z))
    for room in spec.rooms:
        x0, z0, x1, z1 = room.rect
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, fill=False, lw=1.2, ec="#555"))
        ax.text(
            (x0 + x1) / 2,
            (z0 + z1) / 2,
            room.type.replace("_", " "),
            ha="center",
            va="center",
            fontsize=8,
            color="#333",
        )
    for obj in spec.objects:
        (x0, _, z0), (x1, _, z1) = obj.bounds()
        color = np.asarray(obj.color) / 255.0
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, fc=color, ec="k", lw=0.4, alpha=0.9))
    goals = np.asarray([g.position for g in episode.goals])
    ax.scatter(
        goals[:, 0],
        goals[:, 2],
        marker="*",
        s=220,
        c="gold",
        ec="k",
        zorder=5,
        label=f"goal: {episode.object_category}",
    )
    views = np.concatenate([g.view_points for g in episode.goals])
    ax.scatter(views[:, 0], views[:, 2], s=4, c="orange", zorder=4, label="goal view points")
    start = np.asarray(episode.start_position)
    ax.scatter([start[0]], [start[2]], marker="o", s=90, c="tab:blue", ec="k", zorder=6, label="start")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world z (m)")
    ax.set_title(f"{spec.scene_id}: {len(spec.rooms)} rooms, {spec.area:.0f} m², {len(spec.objects)} objects")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    fig.tight_layout()
    top_path = out_dir / "topdown.png"
    fig.savefig(top_path, dpi=110)
    plt.close(fig)
    written.append(top_path)

    glb_path = export_glb(spec, out_dir / f"{spec.scene_id}.glb")
    written.append(Path(glb_path))
    return written
