"""PNG renders (matplotlib, Agg): the candidate fingerpads as depth maps, and the winning
fingers with the planned grasps."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from .fuse import clean_mesh  # noqa: E402
from .parts import MM  # noqa: E402
from .quality import pad_surface  # noqa: E402
from .setops import fingerpad, to_trimesh  # noqa: E402


def _mesh3d(ax, mesh, color, alpha=1.0, max_faces=6000):
    tri = mesh.triangles
    if len(tri) > max_faces:
        tri = tri[np.linspace(0, len(tri) - 1, max_faces).astype(int)]
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
    base = np.array(matplotlib.colors.to_rgb(color))
    pc = Poly3DCollection(tri * 1000, facecolors=np.clip(shade[:, None] * base, 0, 1),
                          edgecolors="none", alpha=alpha)
    ax.add_collection3d(pc)
    return tri.reshape(-1, 3) * 1000


def _equal(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")


def render_candidates(res, path: Path, max_cols: int = 6, max_show: int = 36) -> None:
    """Each candidate's two pads as depth maps (pad surface height above S's inner face)."""
    st = res.cfg.sample
    L, W, T, D = st.length_mm * MM, st.width_mm * MM, st.thickness_mm * MM, st.penetration_mm * MM
    cands = sorted(res.candidates, key=lambda c: -c.Q)[:max_show]
    cols = min(max_cols, len(cands))
    rows = int(np.ceil(len(cands) / cols))
    fig, axes = plt.subplots(rows, 2 * cols, figsize=(2.0 * 2 * cols, 2.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for j, c in enumerate(cands):
        for k, side in enumerate((-1, 1)):
            geoms = [pr.geoms[(c.choice[m], side)] for m, pr in enumerate(res.poses)]
            P, _ = fingerpad(geoms, L, W, T, D, res.cfg.filter.block_factor)
            u = pad_surface(to_trimesh(P), res.grid, T) / MM
            ax = axes[j // cols, 2 * (j % cols) + k]
            ax.imshow(u, origin="lower", cmap="viridis", vmin=0, vmax=D / MM,
                      extent=[-L / 2 / MM, L / 2 / MM, 0, W / MM])
            ax.set_title(f"i={c.i} {'L' if side < 0 else 'R'}" + (f"\nQ={c.Q:.0f}" if k == 0 else ""),
                         fontsize=8, color="red" if c is res.best else "black")
    fig.suptitle("FCSO candidate pads (pad surface height, mm; 0 = S's inner face)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def render_winner(res, path: Path) -> None:
    """The fused fingers, and each planned grasp: the part in its pose with both pads in place."""
    n = len(res.poses)
    fig = plt.figure(figsize=(4.2 * (n + 1), 4.2))
    ax = fig.add_subplot(1, n + 1, 1, projection="3d")
    pts = []
    for side, col, dx in ((-1, "tab:purple", -30), (1, "tab:purple", 30)):
        m = clean_mesh(res.fingers[side])
        m.apply_translation([dx * MM, 0, 0])
        pts.append(_mesh3d(ax, m, col))
        pad = clean_mesh(res.pads[side])
        pad.apply_translation([dx * MM, -0.05 * MM, 0])
        pts.append(_mesh3d(ax, pad, "tab:orange"))
    _equal(ax, np.vstack(pts))
    ax.view_init(20, -60)
    ax.set_title(f"best fingers i={res.best.i}, Q={res.best.Q:.0f} mm^2", fontsize=9)
    for m, pr in enumerate(res.poses):
        ax = fig.add_subplot(1, n + 1, m + 2, projection="3d")
        pts = [_mesh3d(ax, pr.pose.mesh, "lightgray", 0.6)]
        p = pr.kept[res.best.choice[m]]
        for side in (-1, 1):
            pad = to_trimesh(res.pads[side])
            pad.apply_transform(p.frames[side].finger_to_world())
            pts.append(_mesh3d(ax, pad, "tab:orange"))
        _equal(ax, np.vstack(pts))
        ax.view_init(25, -50)
        ax.set_title(f"{p.label}  E={res.best.E[m]:.0f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def render_all(res, out: Path) -> dict:
    files = {"candidates_png": str(out / "candidates.png"), "winner_png": str(out / "winner.png")}
    render_candidates(res, out / "candidates.png")
    render_winner(res, out / "winner.png")
    return files
