# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Pictures of floor plans, layouts and localization results (matplotlib, ROS-free, no display needed).

Figures are built as :class:`matplotlib.figure.Figure` objects without ``pyplot``: no global state, no GUI backend,
nothing to close, safe in threads and tests; :func:`save_png` renders them with the Agg canvas. Every ``draw_*``
function draws onto a given axes and returns the artists it added (what the tests count); every ``*_figure``
function builds a whole figure of ``size`` inches per panel at ``dpi`` (so a PNG has ``size * dpi`` pixels).

What is drawn:

* floor plan: walls (grey, width by attenuation) and obstacles (brown), the extent as the axes limits;
* beacons: one marker collection per channel, colour = channel, marker diameter doubling every +10 dB of transmit
  power (as the RViz markers of the field node), a legend ``ch<c> (n)``;
* per-location error heat map (Schaff et al. Fig. 3): RMSE at each test location, linearly interpolated onto a grid
  (nearest value outside the locations' convex hull), blank outside the free space, test locations as dots;
* SBL face map: each face a random (seeded) colour, unmapped cells blank;
* error CDF: one empirical CDF per method;
* trajectory: ground truth, estimates per method and their ``level`` (95 %) covariance ellipses.
"""
from __future__ import annotations

import colorsys
import io
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PathCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import FuncFormatter

from beacon_sim.fileio import atomic_write_bytes
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout

from .facemap import FaceViews
from .metrics import chi2_2_ppf, pair_by_stamp

DEFAULT_DPI = 100
PANEL_SIZE = (7.0, 6.0)  # inches per panel
WALL_COLOR = "0.25"
OBSTACLE_COLOR = (0.55, 0.35, 0.15)
BEACON_AREA = 64.0  # marker area (points^2) of a 0 dB beacon
TRUTH_COLOR = "black"


# ---- colours and sizes ---------------------------------------------------------------------------------------------
def channel_colors(channels: int) -> np.ndarray:
    """
    Return (C, 4) RGBA colours, one per channel.

    The tab10 / tab20 qualitative colours when they suffice, else golden-ratio hue steps (neighbouring channels
    stay far apart on the colour wheel).
    """
    from matplotlib import colormaps
    if channels <= 10:
        return colormaps["tab10"](np.arange(channels))
    if channels <= 20:
        return colormaps["tab20"](np.arange(channels))
    return np.array([(*colorsys.hsv_to_rgb((c * 0.6180339887) % 1.0, 0.85, 0.9), 1.0) for c in range(channels)])


def method_colors(count: int) -> np.ndarray:
    """(M, 4) RGBA per method: matplotlib's Set1 (distinct from the tab10 channel colours of few-channel layouts)."""
    from matplotlib import colormaps
    return colormaps["Set1"](np.arange(count) % 9)


def marker_areas(tx_power_db: np.ndarray, base: float = BEACON_AREA) -> np.ndarray:
    """Scatter marker areas (points^2): diameter ``d = d0 * 2^(P / 10 dB)`` clipped to [d0 / 4, 4 d0], area ~ d^2."""
    scale = np.clip(np.power(2.0, np.asarray(tx_power_db, dtype=float) / 10.0), 0.25, 4.0)
    return base * scale ** 2


def face_colors(count: int, seed: int = 0) -> np.ndarray:
    """(F, 4) random light-to-mid RGBA colours, one per face (seeded: the same map always looks the same)."""
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.3, 0.95, size=(count, 3))
    return np.concatenate([rgb, np.ones((count, 1))], axis=1)


# ---- figures -------------------------------------------------------------------------------------------------------
def new_figure(panels: int = 1, *, size: tuple[float, float] = PANEL_SIZE, dpi: int = DEFAULT_DPI
               ) -> tuple[Figure, list[Axes]]:
    """
    Return a figure of ``panels`` axes side by side, ``size`` inches each.

    The PNG is ``panels * w * dpi`` x ``h * dpi`` pixels.
    """
    if panels < 1:
        raise ValueError("a figure needs at least one panel")
    fig = Figure(figsize=(size[0] * panels, size[1]), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    return fig, list(axes)


def png_bytes(fig: Figure, dpi: int | None = None) -> bytes:
    """Return the figure as PNG bytes at its own size (no tight cropping: the pixel size is what was asked for)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi or fig.dpi)
    return buffer.getvalue()


def save_png(fig: Figure, path: str | os.PathLike, dpi: int | None = None) -> Path:
    """Write the figure as a PNG atomically (never a half-written picture)."""
    path = Path(path)
    atomic_write_bytes(path, png_bytes(fig, dpi))
    return path


# ---- floor plan and beacons ------------------------------------------------------------------------------------------
def draw_floorplan(ax: Axes, plan: FloorPlan) -> dict[str, object]:
    """
    Walls (line width ~ attenuation, 1 = a standard wall) and obstacles; equal aspect over the plan's extent.

    Returns ``{"walls": LineCollection | None, "obstacles": [Polygon, ...]}``.
    """
    walls = None
    if len(plan.walls):
        widths = 1.5 * np.clip(np.asarray(plan.wall_attenuation, dtype=float), 0.3, 4.0)
        walls = LineCollection(plan.walls.reshape(-1, 2, 2), colors=WALL_COLOR, linewidths=widths, zorder=3,
                               capstyle="round")
        ax.add_collection(walls)
    obstacles = []
    for obstacle in plan.obstacles:
        patch = Polygon(np.asarray(obstacle.polygon), closed=True, facecolor=(*OBSTACLE_COLOR, 0.35),
                        edgecolor=OBSTACLE_COLOR, linewidth=1.2, zorder=3)
        ax.add_patch(patch)
        obstacles.append(patch)
    ax.add_patch(Polygon([(0, 0), (plan.width, 0), (plan.width, plan.height), (0, plan.height)], closed=True,
                         fill=False, edgecolor=WALL_COLOR, linewidth=1.0, zorder=3))
    pad = 0.02 * max(plan.width, plan.height)
    ax.set_xlim(-pad, plan.width + pad)
    ax.set_ylim(-pad, plan.height + pad)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x [{plan.units}]")
    ax.set_ylabel(f"y [{plan.units}]")
    if any(plan.origin):  # drawn in the plan frame, labelled in the map frame that poses and layouts use
        for axis, offset in ((ax.xaxis, plan.origin[0]), (ax.yaxis, plan.origin[1])):
            axis.set_major_formatter(FuncFormatter(lambda v, _pos, o=offset: f"{v + o:g}"))
        ax.set_xlabel(f"x [{plan.units}], map frame")
    return {"walls": walls, "obstacles": obstacles}


def draw_beacons(ax: Axes, layout: Layout, *, legend: bool = True, labels: bool = False
                 ) -> dict[int, PathCollection]:
    """
    One marker collection per used channel (colour = channel, area by transmit power); ``channel -> collection``.

    ``labels`` writes each beacon's id next to it (readable for a few dozen beacons).
    """
    colors = channel_colors(layout.channels)
    areas = marker_areas(layout.tx_power_db)
    out: dict[int, PathCollection] = {}
    for c in np.unique(layout.channel).tolist():
        rows = np.flatnonzero(layout.channel == c)
        out[int(c)] = ax.scatter(layout.positions[rows, 0], layout.positions[rows, 1], s=areas[rows],
                                 color=colors[c], edgecolors="black", linewidths=0.6, zorder=5,
                                 label=f"ch{c} ({len(rows)})")
    if labels:
        for name, (x, y) in zip(layout.beacon_ids, layout.positions):
            ax.annotate(name, (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7, zorder=6)
    if legend and out:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, title="channel (beacons)",
                  title_fontsize=8, markerscale=0.7, borderaxespad=0.0, ncols=1 + len(out) // 24)
    return out


def layout_figure(plan: FloorPlan, layout: Layout | None = None, *, title: str | None = None,
                  size: tuple[float, float] = PANEL_SIZE, dpi: int = DEFAULT_DPI) -> Figure:
    fig, (ax,) = new_figure(size=size, dpi=dpi)
    draw_floorplan(ax, plan)
    if layout is not None:
        draw_beacons(ax, layout.in_plan_frame(plan), labels=layout.count <= 40)
    ax.set_title(title or layout_title(plan, layout))
    return fig


def layout_title(plan: FloorPlan, layout: Layout | None) -> str:
    if layout is None:
        return plan.name
    return f"{plan.name}: {layout.count} beacons on {layout.channels} channel{'s' * (layout.channels != 1)}"


# ---- error heat map --------------------------------------------------------------------------------------------------
def interpolate_errors(plan: FloorPlan, locations: np.ndarray, values: np.ndarray, step: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ma.MaskedArray]:
    """
    Per-location values onto a cell grid over the floor: (x edges (nx+1,), y edges (ny+1,), (ny, nx) masked).

    Linear (Delaunay) interpolation inside the locations' convex hull, the nearest location's value outside it;
    cells whose centre is not free space are masked. Fewer than three non-collinear locations: nearest only.
    """
    from scipy.interpolate import griddata
    from scipy.spatial import QhullError

    locations = np.asarray(locations, dtype=float).reshape(-1, 2)
    values = np.asarray(values, dtype=float).reshape(-1)
    if len(locations) != len(values) or not len(values):
        raise ValueError(f"need as many values as locations (got {len(values)} and {len(locations)})")
    keep = np.isfinite(values)
    locations, values = locations[keep], values[keep]
    step = step or max(plan.width, plan.height) / 120.0
    nx, ny = max(1, int(round(plan.width / step))), max(1, int(round(plan.height / step)))
    xe, ye = np.linspace(0.0, plan.width, nx + 1), np.linspace(0.0, plan.height, ny + 1)
    cx, cy = np.meshgrid(0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1]))  # (ny, nx)
    centres = np.stack([cx.ravel(), cy.ravel()], 1)
    grid = np.full(len(centres), np.nan)
    if len(values):
        nearest = griddata(locations, values, centres, method="nearest")
        if len(values) >= 3:
            try:
                grid = griddata(locations, values, centres, method="linear")
            except QhullError:  # collinear or duplicate locations: no triangulation
                pass
        grid = np.where(np.isfinite(grid), grid, nearest)
    mask = ~plan.is_free(centres) | ~np.isfinite(grid)
    return xe, ye, np.ma.masked_array(grid, mask).reshape(ny, nx)


def draw_error_heatmap(ax: Axes, plan: FloorPlan, locations: np.ndarray, values: np.ndarray, *,
                       step: float | None = None, vmax: float | None = None, cmap: str = "viridis",
                       label: str = "RMSE", show_locations: bool = True):
    """Draw the interpolated map (a QuadMesh, returned) with a colour bar, optionally the test locations as dots."""
    xe, ye, grid = interpolate_errors(plan, locations, values, step)
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    top = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    mesh = ax.pcolormesh(xe, ye, grid, cmap=cmap, vmin=0.0, vmax=top if top > 0 else 1.0, shading="flat", zorder=1)
    ax.figure.colorbar(mesh, ax=ax, label=f"{label} [{plan.units}]", shrink=0.85)
    if show_locations:
        pts = np.asarray(locations, dtype=float).reshape(-1, 2)
        ax.scatter(pts[:, 0], pts[:, 1], s=2.0, color="white", alpha=0.6, linewidths=0, zorder=2)
    return mesh


def heatmap_figure(plan: FloorPlan, locations: np.ndarray, values: np.ndarray, layout: Layout | None = None, *,
                   title: str | None = None, step: float | None = None, size: tuple[float, float] = PANEL_SIZE,
                   dpi: int = DEFAULT_DPI) -> Figure:
    fig, (ax,) = new_figure(size=size, dpi=dpi)
    draw_error_heatmap(ax, plan, locations, values, step=step)
    draw_floorplan(ax, plan)
    if layout is not None:
        draw_beacons(ax, layout.in_plan_frame(plan), legend=False)
    ax.set_title(title or "RMSE per test location")
    return fig


# ---- face map --------------------------------------------------------------------------------------------------------
def draw_face_map(ax: Axes, face_map: FaceViews, *, seed: int = 0, alpha: float = 0.85):
    """Faces as an image over the map's box, each face one random colour; returns the AxesImage."""
    labels = face_map.labels.T  # (ny, nx), row = y
    rgba = face_colors(face_map.face_count, seed)[np.maximum(labels, 0)]
    rgba[..., 3] = np.where(labels >= 0, alpha, 0.0)
    x0, y0, x1, y1 = face_map.box
    return ax.imshow(rgba, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest", zorder=1)


def face_map_figure(plan: FloorPlan, face_map: FaceViews, layout: Layout | None = None, *, title: str | None = None,
                    seed: int = 0, size: tuple[float, float] = PANEL_SIZE, dpi: int = DEFAULT_DPI) -> Figure:
    fig, (ax,) = new_figure(size=size, dpi=dpi)
    draw_face_map(ax, face_map, seed=seed)
    draw_floorplan(ax, plan)
    if layout is not None:
        draw_beacons(ax, layout.in_plan_frame(plan), legend=False)
    ax.set_title(title or f"{face_map.face_count} faces (mean area {face_map.mean_area:.3g} {plan.units}^2)")
    return fig


# ---- error CDF -------------------------------------------------------------------------------------------------------
def draw_error_cdf(ax: Axes, errors: Mapping[str, np.ndarray], *, units: str = "",
                   thresholds: Sequence[float] = ()) -> dict[str, object]:
    """
    Draw the empirical CDF ``F(e) = #{e_i <= e} / N`` of each named error set.

    One step line each, legend with the RMSE; dashed verticals at ``thresholds``. Returns ``name -> Line2D``.
    """
    lines = {}
    colors = method_colors(max(1, len(errors)))
    for name, errs in errors.items():
        e = np.sort(np.asarray(errs, dtype=float).reshape(-1))
        e = e[np.isfinite(e)]
        if not e.size:
            continue
        rmse = float(np.sqrt(np.mean(e ** 2)))
        x = np.concatenate([[0.0], e])
        y = np.arange(e.size + 1) / e.size
        (lines[name],) = ax.step(x, y, where="post", color=colors[len(lines)], label=f"{name} (RMSE {rmse:.3g})")
    for t in thresholds:
        ax.axvline(t, color="0.6", linestyle="--", linewidth=0.8)
    ax.set_ylim(0.0, 1.01)
    ax.set_xlim(left=0.0)
    ax.set_xlabel(f"position error [{units}]" if units else "position error")
    ax.set_ylabel("fraction of estimates")
    ax.grid(True, alpha=0.3)
    if lines:
        ax.legend(loc="lower right", fontsize=8)
    return lines


def cdf_figure(errors: Mapping[str, np.ndarray], *, units: str = "", thresholds: Sequence[float] = (),
               title: str | None = None, size: tuple[float, float] = PANEL_SIZE, dpi: int = DEFAULT_DPI) -> Figure:
    fig, (ax,) = new_figure(size=size, dpi=dpi)
    draw_error_cdf(ax, errors, units=units, thresholds=thresholds)
    ax.set_title(title or "Error CDF")
    return fig


# ---- trajectory ------------------------------------------------------------------------------------------------------
def ellipse_axes(covariance: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """
    Full axis lengths and orientation of the ``level`` confidence ellipses of (N, 2, 2) covariances.

    The ellipse ``x^T S^-1 x = chi2_2(level)`` has semi-axes ``sqrt(chi2 * lambda_k)`` along the eigenvectors of S.
    Returns (width along the major axis, height, angle of the major axis in degrees, valid mask); a covariance that
    is not finite and positive definite gets no ellipse (``valid`` False, sizes 0).
    """
    cov = np.asarray(covariance, dtype=float).reshape(-1, 2, 2)
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    finite = np.all(np.isfinite(sym), axis=(1, 2))
    safe = np.where(finite[:, None, None], sym, np.eye(2))
    eigval, eigvec = np.linalg.eigh(safe)  # ascending
    valid = finite & (eigval[:, 0] > 0)
    k = chi2_2_ppf(level)
    major = np.where(valid, 2.0 * np.sqrt(k * np.maximum(eigval[:, 1], 0.0)), 0.0)
    minor = np.where(valid, 2.0 * np.sqrt(k * np.maximum(eigval[:, 0], 0.0)), 0.0)
    angle = np.degrees(np.arctan2(eigvec[:, 1, 1], eigvec[:, 0, 1]))
    return major, minor, angle, valid


def draw_trajectory(ax: Axes, truth: np.ndarray | None, estimates: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                    level: float = 0.95, max_ellipses: int = 150) -> dict[str, object]:
    """
    Draw the ground truth and each method's estimates with their covariance ellipses.

    Ground truth as a black line, each method's estimates as dots and (every k-th, at most ``max_ellipses`` per
    method) its ``level`` covariance ellipses. ``estimates``: name -> (positions (N, 2), covariances (N, 2, 2)).

    Returns ``{"truth": Line2D | None, "<name>": PathCollection, "<name> ellipses": EllipseCollection}``.
    """
    out: dict[str, object] = {"truth": None}
    if truth is not None and len(truth):
        t = np.asarray(truth, dtype=float).reshape(-1, 2)
        (out["truth"],) = ax.plot(t[:, 0], t[:, 1], color=TRUTH_COLOR, linewidth=1.2, label="ground truth",
                                  zorder=4)
    colors = method_colors(max(1, len(estimates)))
    for (name, (pos, cov)), color in zip(estimates.items(), colors):
        pos = np.asarray(pos, dtype=float).reshape(-1, 2)
        out[name] = ax.scatter(pos[:, 0], pos[:, 1], s=6.0, color=color, linewidths=0, zorder=6, label=name)
        stride = max(1, -(-len(pos) // max_ellipses))
        major, minor, angle, valid = ellipse_axes(np.asarray(cov)[::stride], level)
        keep = valid
        ellipses = EllipseCollection(major[keep], minor[keep], angle[keep], units="xy",
                                     offsets=pos[::stride][keep], offset_transform=ax.transData,
                                     facecolors="none", edgecolors=[to_rgba(color, 0.5)], linewidths=0.7,
                                     zorder=5)
        ax.add_collection(ellipses)
        out[f"{name} ellipses"] = ellipses
    if estimates or out["truth"] is not None:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    return out


def trajectory_figure(plan: FloorPlan, truth: np.ndarray | None,
                      estimates: Mapping[str, tuple[np.ndarray, np.ndarray]], layout: Layout | None = None, *,
                      level: float = 0.95, title: str | None = None, size: tuple[float, float] = PANEL_SIZE,
                      dpi: int = DEFAULT_DPI) -> Figure:
    """``truth`` and the estimates' positions are in the map frame (as poses are published and recorded)."""
    fig, (ax,) = new_figure(size=size, dpi=dpi)
    draw_floorplan(ax, plan)
    if layout is not None:
        for collection in draw_beacons(ax, layout.in_plan_frame(plan), legend=False).values():
            collection.set_alpha(0.5)
    truth = None if truth is None else plan.from_map(truth)
    estimates = {name: (plan.from_map(position), cov) for name, (position, cov) in estimates.items()}
    draw_trajectory(ax, truth, estimates, level=level)
    ax.set_title(title or f"trajectory, estimates and {100 * level:g} % ellipses")
    return fig


# ---- recordings ----------------------------------------------------------------------------------------------------
def paired_errors(stamp: np.ndarray, position: np.ndarray, truth_stamp: np.ndarray, truth_position: np.ndarray
                  ) -> np.ndarray:
    """
    Return the errors ``||p_hat - p||`` of the estimates whose stamp has a ground truth.

    They are paired as :func:`beacon_localizer.metrics.evaluate_localizer` pairs them
    (:func:`~beacon_localizer.metrics.pair_by_stamp`).
    """
    pose_rows, truth_rows = pair_by_stamp(stamp, truth_stamp)
    est = np.asarray(position, dtype=float).reshape(-1, 2)[pose_rows]
    true = np.asarray(truth_position, dtype=float).reshape(-1, 2)[truth_rows]
    return np.linalg.norm(est - true, axis=1)


def demo_figures(run_dir: str | os.PathLike, scene, recordings: Mapping, reports: Mapping,
                 layouts: Mapping | None = None) -> dict[str, Path]:
    """
    Write the ``beacon demo`` pictures in ``run_dir``.

    Layout, trajectory vs estimates (95 % ellipses) per ground-truth topic, error CDF of every pose topic.
    ``recordings``: truth topic -> LocalizationRecording; ``reports``: pose topic -> LocalizerReport (only its keys
    are used); ``layouts``: truth topic -> the layout its localizers used (default ``scene.layout``). Returns
    name -> PNG path.
    """
    run_dir = Path(run_dir)
    out = {"layout": save_png(layout_figure(scene.plan, scene.layout), run_dir / "layout.png")}
    errors = {}
    for k, (truth_topic, rec) in enumerate(recordings.items()):
        order = np.argsort(rec.truth_stamp, kind="stable")
        estimates = {topic.lstrip("/"): (p.position, p.covariance) for topic, p in rec.poses.items()}
        suffix = "" if len(recordings) == 1 else f"_{k}"
        fig = trajectory_figure(scene.plan, rec.truth_position[order], estimates,
                                (layouts or {}).get(truth_topic, scene.layout),
                                title=f"{truth_topic.lstrip('/')}: trajectory and 95 % ellipses")
        out[f"trajectory{suffix}"] = save_png(fig, run_dir / f"trajectory{suffix}.png")
        for topic, p in rec.poses.items():
            if topic in reports or not reports:
                errors[topic.lstrip("/")] = paired_errors(p.stamp, p.position, rec.truth_stamp, rec.truth_position)
    if errors:
        out["error_cdf"] = save_png(cdf_figure(errors, units=scene.plan.units), run_dir / "error_cdf.png")
    return out


# ---- calibration --------------------------------------------------------------------------------------------------
def residual_maps_figure(plan: FloorPlan, layout: Layout, radio_map, survey_points: np.ndarray,
                         rms: Sequence[tuple[float, float]] | None = None, *, columns: int = 4) -> Figure:
    """One panel per beacon: its residual map R_b (dB, shared colour scale), the surveyed points and the beacon."""
    n = radio_map.count
    cols = min(columns, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(PANEL_SIZE[0] * cols * 0.8, PANEL_SIZE[1] * rows * 0.8), dpi=DEFAULT_DPI,
                 layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).reshape(-1)
    limit = max(1.0, float(np.abs(radio_map.residual_db).max()))
    step = radio_map.step
    x0, y0 = radio_map.origin
    nx, ny = radio_map.residual_db.shape[1:]
    extent = (x0 - step / 2, x0 + (nx - 0.5) * step, y0 - step / 2, y0 + (ny - 0.5) * step)
    index = {b: i for i, b in enumerate(layout.beacon_ids)}
    layout = layout.in_plan_frame(plan)
    image = None
    for ax, (k, bid) in zip(axes, enumerate(radio_map.ids)):
        image = ax.imshow(radio_map.residual_db[k].T, origin="lower", extent=extent, cmap="RdBu_r", vmin=-limit,
                          vmax=limit, zorder=1)
        draw_floorplan(ax, plan)
        ax.scatter(survey_points[:, 0], survey_points[:, 1], s=4, c="k", zorder=4)
        if bid in index:
            x, y = layout.positions[index[bid]]
            ax.scatter([x], [y], s=80, marker="*", c="gold", edgecolors="k", zorder=5)
        title = bid if rms is None else f"{bid}: {rms[k][0]:.1f} -> {rms[k][1]:.1f} dB"
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("")
        ax.set_ylabel("")
    for ax in axes[n:]:
        ax.set_axis_off()
    if image is not None:
        fig.colorbar(image, ax=list(axes[:n]), shrink=0.6, label="residual map R_b [dB]")
    return fig
