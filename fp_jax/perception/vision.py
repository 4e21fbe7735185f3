"""Camera path of the state extraction (paper Sec. IV-B, Fig. 1): RGB frame -> state vector s.

Steps (host code, numpy + OpenCV, used by the hardware loop and by the synthetic rig):

1. crop the 200x200 window (`VisionConfig.crop`, a `fp_jax.perception.camera.Crop`) and convert to grey;
2. Gaussian blur (3x3) and Canny edge detection;
3. remove the nozzle and other irrelevant objects (the paper's step 2): the extruder (every row
   more than `above_tip_px` above the nozzle tip, and a wedge around the tip that widens upward
   like the nozzle cone; the tip pixel is known from the arm position and the calibrated camera),
   the bed (rows at or below the image of the bed line z = 0, minus `bed_margin_px`), the static
   background (with a `background` frame of the empty scene: edges where the frame does not
   differ from it by `background_diff` grey levels, `background_dilate_px` around), specks
   (8-connected components smaller than `min_component_px`), and every edge not connected to the
   strand (components more than 2 `link_px` apart from the one at the nozzle tip, or from the
   largest one when no component touches the tip). The filament is extruded from the tip
   downward and sags, so it never lies above the tip: the prior that lets the extruder be masked;
4. per row i, the centre of the remaining edge pixels, (min column + max column) / 2, and the
   state s(i) = that centre + 1 (1-based column, as the paper's matrix index), 0 on rows with no
   edge. The binary edge image I_t (uint8 0/1) is what the reward (Eq. 12) correlates with H_t;
5. plausibility: the nozzle must be seen where the arm puts it (`nozzle_tolerance_px`; a
   flipped or shifted frame, a moved camera), the strand no wider across its own direction than
   `max_width_px` and its centre line continuous (row-to-row jumps up to `max_jump_px`), each on
   all but a fraction `max_bad_rows` of its rows (and at least `min_bad_rows`), and it must reach
   down to the bed it is pinned to (within
   `bed_reach_px` of the bed line: a strand cut off by clutter or torn); otherwise the status is
   IMPLAUSIBLE.

Bad input never raises inside OpenCV: a blank frame, a frame of the wrong size or dtype, a frame
with no filament or an implausible one returns a `VisionResult` with s = 0 and a `status` flag
(and, for IMPLAUSIBLE, the edges it rejected, for inspection).
"""

from __future__ import annotations

import dataclasses
import enum

import cv2
import jax.numpy as jnp
import numpy as np

from fp_jax.perception.camera import CROP_SIZE, Camera, Crop, detect_nozzle_tip


class VisionStatus(enum.IntEnum):
    """Outcome of `extract_state`."""

    OK = 0
    BLANK_FRAME = 1  # (almost) uniform image: lens cap, camera not ready
    WRONG_SIZE = 2  # frame shape does not match the configured frame / crop
    WRONG_FORMAT = 3  # not a uint8 grey or RGB image
    NO_FILAMENT = 4  # no filament edges left after removing nozzle, bed and specks
    IMPLAUSIBLE = 5  # edges left, but not a strand at the nozzle (clutter, noise, flipped frame)


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """Camera-path settings (pixels unless stated). `crop` is the square 200x200 window of the
    frame the state is read from."""

    frame_height: int = 260
    frame_width: int = 260
    crop: Crop = Crop(30, 30, CROP_SIZE, CROP_SIZE)
    blur_ksize: int = 3  # Gaussian blur before Canny (0 or 1: none)
    canny_low: float = 30.0
    canny_high: float = 90.0
    blank_std: float = 2.0  # grey-level std below which a crop is blank
    nozzle_half_width_px: float = 3.5  # half-width of the masked wedge at the tip row
    nozzle_slope: float = 1.0  # extra half-width per row above the tip
    nozzle_below_px: float = 1.0  # the wedge reaches this far below the tip
    above_tip_px: float = 4.0  # rows further above the tip are all extruder
    bed_margin_px: float = 1.0  # rows with v >= v_bed - margin are bed
    min_component_px: int = 5  # smaller edge components are specks
    min_rows: int = 3  # fewer rows with filament edges -> NO_FILAMENT
    background_diff: float = 12.0  # grey levels: closer to the background frame is background
    background_dilate_px: int = 2  # foreground grown by this (edges lie on its border)
    link_px: int = 4  # edge components closer than 2 link_px belong together
    seed_radius_px: float = 8.0  # a component this close to the tip pixel is the strand
    nozzle_tolerance_px: float = 3.0  # nozzle seen this far from where the arm puts it: flipped
    max_width_px: float = 12.0  # strand width across its direction (0.8 mm strand: ~4 px)
    max_jump_px: float = 12.0  # centre-line jump between adjacent rows
    max_bad_rows: float = 0.05  # fraction of rows allowed to break the two limits above ...
    min_bad_rows: int = 8  # ... and at least this many (a short, nearly level strand has a few wide rows)
    bed_reach_px: float = 8.0  # the strand (pinned to the bed) ends at most this far above the bed line

    def __post_init__(self):
        if self.crop.width != self.crop.height:
            raise ValueError(f"VisionConfig.crop must be square (the state has one entry per row), got {self.crop}")
        if not self.crop.fits(self.frame_height, self.frame_width):
            raise ValueError(f"VisionConfig.crop {self.crop} does not fit a {self.frame_height}x{self.frame_width} frame")

    @property
    def crop_size(self) -> int:
        """Side of the square crop, pixels."""
        return self.crop.width


@dataclasses.dataclass(frozen=True)
class VisionResult:
    """State vector and images of one frame. Images are 200x200; masks/edges uint8 0/1."""

    state: np.ndarray  # (200,) float32, 1-based centre column per row, 0 = no filament
    edges: np.ndarray  # (200, 200) uint8 0/1: filament edges I_t
    all_edges: np.ndarray  # (200, 200) uint8 0/1: Canny output before filtering
    centre_image: np.ndarray  # (200, 200) uint8 0/1: the centring curve (one pixel per row)
    crop: np.ndarray  # (200, 200, 3) or (200, 200) uint8 crop (zeros if unavailable)
    status: VisionStatus
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == VisionStatus.OK


def _empty(cfg: VisionConfig, status: VisionStatus, message: str, crop=None, all_edges=None) -> VisionResult:
    n = cfg.crop_size
    z2 = np.zeros((n, n), np.uint8)
    return VisionResult(
        state=np.zeros(n, np.float32),
        edges=z2,
        all_edges=z2 if all_edges is None else all_edges,
        centre_image=z2.copy(),
        crop=np.zeros((n, n, 3), np.uint8) if crop is None else crop,
        status=status,
        message=message,
    )


def _check_format(img: np.ndarray, cfg: VisionConfig):
    if not isinstance(img, np.ndarray):
        return _empty(cfg, VisionStatus.WRONG_FORMAT, f"frame must be a numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        return _empty(cfg, VisionStatus.WRONG_FORMAT, f"frame must be uint8, got {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[-1] in (1, 3))):
        return _empty(cfg, VisionStatus.WRONG_FORMAT, f"frame must be (H, W) or (H, W, 3), got {img.shape}")
    return None


def filament_mask(camera: Camera, tip_xz, cfg: VisionConfig = VisionConfig()) -> np.ndarray:
    """(200, 200) bool: pixels where filament edges are kept (not extruder, not bed).

    tip_xz: nozzle tip (x, z) metres from the arm, or None when the extruder is out of view.
    """
    n = cfg.crop_size
    A = np.asarray(camera.A, dtype=np.float64)
    vv, uu = np.mgrid[0:n, 0:n].astype(np.float64)
    keep = np.ones((n, n), bool)
    # Bed: image of the line z = 0, v = d x + f with x = (u - c) / a (the bed spans all columns).
    a, c, d, f = A[0, 0], A[0, 2], A[1, 0], A[1, 2]
    v_bed = d * (uu - c) / a + f if abs(a) > 1e-12 else np.full_like(uu, f)
    keep &= vv < v_bed - cfg.bed_margin_px
    if tip_xz is not None:
        tip = np.asarray(tip_xz, dtype=np.float64).reshape(2)
        u_t, v_t = A[:, :2] @ tip + A[:, 2]
        keep &= vv >= v_t - cfg.above_tip_px
        up = np.maximum(v_t - vv, 0.0)
        wedge = (vv <= v_t + cfg.nozzle_below_px) & (
            np.abs(uu - u_t) <= cfg.nozzle_half_width_px + cfg.nozzle_slope * up
        )
        keep &= ~wedge
    return keep


def visible_rows(camera: Camera, tip_xz, centre_px, half_width_px, cfg: VisionConfig = VisionConfig()):
    """(H,) float 0/1, jnp: the rows whose filament the camera path reports, given the strand's
    centre column per row `centre_px` (0-based pixels), its half width (pixels) and the nozzle
    tip (x, z) m.

    Mirrors `filament_mask` row by row: rows at or below the bed line less the margin and rows
    more than `above_tip_px` above the tip are not seen, nor are rows beside the tip where both
    of the strand's edges fall inside the nozzle's wedge. The simulated path multiplies its rows
    by this, so both paths score the same rows."""
    A = camera.A
    v = jnp.arange(camera.height, dtype=jnp.float32)
    u = jnp.asarray(centre_px, jnp.float32)
    a, c, d, f = A[0, 0], A[0, 2], A[1, 0], A[1, 2]
    v_bed = d * (u - c) / jnp.where(jnp.abs(a) > 1e-12, a, 1.0) + f
    keep = v < v_bed - cfg.bed_margin_px
    tip = jnp.asarray(tip_xz, jnp.float32)
    u_t, v_t = A[:, :2] @ tip + A[:, 2]
    keep &= v >= v_t - cfg.above_tip_px
    reach = cfg.nozzle_half_width_px + cfg.nozzle_slope * jnp.maximum(v_t - v, 0.0)
    in_wedge = (v <= v_t + cfg.nozzle_below_px) & (jnp.abs(u - u_t) + half_width_px <= reach)
    return (keep & ~in_wedge).astype(jnp.float32)


def _remove_specks(edges: np.ndarray, min_px: int) -> np.ndarray:
    if min_px <= 1 or not edges.any():
        return edges
    n, labels, stats, _ = cv2.connectedComponentsWithStats(edges, connectivity=8)
    big = np.zeros(n, bool)
    big[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_px
    return big[labels].astype(np.uint8)


def state_from_edges(edges: np.ndarray) -> np.ndarray:
    """s (H,) float32 from a binary edge image: 1 + (min + max column) / 2 per row, 0 if empty."""
    e = np.asarray(edges) > 0
    W = e.shape[1]
    cols = np.arange(W)
    has = e.any(axis=1)
    cmin = np.where(e, cols, W).min(axis=1)
    cmax = np.where(e, cols, -1).max(axis=1)
    return np.where(has, 0.5 * (cmin + cmax) + 1.0, 0.0).astype(np.float32)


def centre_image_from_state(state: np.ndarray, width: int = CROP_SIZE) -> np.ndarray:
    """Binary image of the centring curve: pixel (i, round(s(i) - 1)) for rows with s(i) > 0."""
    s = np.asarray(state)
    img = np.zeros((s.shape[0], width), np.uint8)
    rows = np.nonzero(s > 0)[0]
    cols = np.clip(np.rint(s[rows] - 1.0).astype(int), 0, width - 1)
    img[rows, cols] = 1
    return img


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    return np.ascontiguousarray(img[..., 0] if img.shape[-1] == 1 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))


def _blur(gray: np.ndarray, cfg: VisionConfig) -> np.ndarray:
    return cv2.GaussianBlur(gray, (cfg.blur_ksize, cfg.blur_ksize), 0) if cfg.blur_ksize > 1 else gray


def foreground(gray_blurred: np.ndarray, background: np.ndarray, cfg: VisionConfig = VisionConfig()) -> np.ndarray:
    """(H, W) bool: where the (blurred grey) crop differs from the empty scene `background`
    (an RGB or grey crop of the same size) by more than `background_diff`, grown by
    `background_dilate_px` so that the edges on its border stay."""
    bg = _blur(_grey(np.asarray(background)), cfg).astype(np.int16)
    fg = (np.abs(gray_blurred.astype(np.int16) - bg) > cfg.background_diff).astype(np.uint8)
    k = 2 * cfg.background_dilate_px + 1
    return cv2.dilate(fg, np.ones((k, k), np.uint8)) > 0 if cfg.background_dilate_px > 0 else fg > 0


def _strand_component(edges: np.ndarray, tip_uv, cfg: VisionConfig) -> np.ndarray:
    """The edges connected (within 2 link_px) to the one at the tip, else to the largest."""
    if not edges.any() or cfg.link_px <= 0:
        return edges
    k = 2 * cfg.link_px + 1
    n, labels = cv2.connectedComponents(cv2.dilate(edges, np.ones((k, k), np.uint8)), connectivity=8)
    if n <= 2:
        return edges
    on = edges > 0
    seed = 0
    if tip_uv is not None:
        vv, uu = np.nonzero(on)
        d = np.hypot(uu - tip_uv[0], vv - tip_uv[1])
        if d.size and d.min() <= cfg.seed_radius_px:
            seed = labels[vv[np.argmin(d)], uu[np.argmin(d)]]
    if seed == 0:
        seed = 1 + int(np.argmax(np.bincount(labels[on], minlength=n)[1:]))
    return (on & (labels == seed)).astype(np.uint8)


def plausibility(state: np.ndarray, edges: np.ndarray, cfg: VisionConfig = VisionConfig(), v_bed=None) -> str:
    """"" when the rows look like one strand, else what is wrong (width, continuity, or, given
    the bed row `v_bed` (px) at the strand's lowest point, a strand that does not reach it)."""
    rows = np.nonzero(state > 0)[0]
    if rows.size < 2:
        return ""
    if v_bed is not None and v_bed < state.shape[0] and rows[-1] < v_bed - cfg.bed_margin_px - 1 - cfg.bed_reach_px:
        return (f"the strand ends at row {rows[-1]}, {v_bed - rows[-1]:.0f} px above the bed it is pinned to "
                "(hidden: by clutter, or by a background frame that still shows an earlier print; or torn)")
    e = edges > 0
    cols = np.arange(e.shape[1])
    span = (np.where(e, cols, -1).max(1) - np.where(e, cols, e.shape[1]).min(1) + 1)[rows]
    lo, hi = np.clip(np.searchsorted(rows, rows - 2), 0, rows.size - 1), np.clip(
        np.searchsorted(rows, rows + 2, side="right") - 1, 0, rows.size - 1)
    slope = np.where(hi > lo, (state[rows[hi]] - state[rows[lo]]) / np.maximum(rows[hi] - rows[lo], 1), 0.0)
    width = span / np.sqrt(1.0 + slope**2)  # across the strand's own direction, px
    adjacent = np.diff(rows) == 1
    jumps = np.abs(np.diff(state[rows]))[adjacent]
    allowed = max(cfg.max_bad_rows * rows.size, cfg.min_bad_rows)
    wide, jumpy = int(np.sum(width > cfg.max_width_px)), int(np.sum(jumps > cfg.max_jump_px))
    problems = []
    if wide > allowed:
        problems.append(f"{wide} of {rows.size} rows wider than {cfg.max_width_px:g} px across the strand "
                        f"(median {np.median(width):.1f} px)")
    if jumpy > allowed:
        problems.append(f"{jumpy} of {rows.size} rows jump more than {cfg.max_jump_px:g} px")
    return "; ".join(problems)


def _nozzle_problem(crop: np.ndarray, tip_uv, cfg: VisionConfig) -> str:
    """"" when the nozzle is seen where the arm puts it (or cannot be checked: grey frame, tip
    outside the crop), else the mismatch. Looks in a window around the expected tip only: the
    nozzle sits above its tip, so the window reaches 24 rows up and 8 down, 16 columns aside."""
    n = cfg.crop_size
    if tip_uv is None or crop.ndim != 3 or crop.shape[-1] != 3 or not (0 <= tip_uv[0] < n and 0 <= tip_uv[1] < n):
        return ""
    u0, v0 = max(int(tip_uv[0]) - 16, 0), max(int(tip_uv[1]) - 24, 0)
    det = detect_nozzle_tip(crop[v0: int(tip_uv[1]) + 9, u0: int(tip_uv[0]) + 17])
    if not det.found:
        return f"no nozzle seen near ({tip_uv[0]:.0f}, {tip_uv[1]:.0f}) px, where the arm puts it"
    uv = np.asarray(det.uv) + [u0, v0]
    off = float(np.hypot(*(uv - tip_uv)))
    if off > cfg.nozzle_tolerance_px:
        return (f"the nozzle is seen at ({uv[0]:.0f}, {uv[1]:.0f}) px, {off:.0f} px from where the arm puts it "
                f"({tip_uv[0]:.0f}, {tip_uv[1]:.0f}): the frame is flipped or shifted, or the camera moved")
    return ""


def extract_state_from_crop(crop: np.ndarray, camera: Camera, tip_xz=None, cfg: VisionConfig = VisionConfig(),
                            background: np.ndarray | None = None) -> VisionResult:
    """Steps 2-5 of the module docstring on an already cropped 200x200 uint8 image;
    `background`: a crop of the empty scene (same size), or None."""
    bad = _check_format(crop, cfg)
    if bad is not None:
        return bad
    n = cfg.crop_size
    if crop.shape[:2] != (n, n):
        return _empty(cfg, VisionStatus.WRONG_SIZE, f"crop must be {n}x{n}, got {crop.shape[:2]}")
    if (camera.height, camera.width) != (n, n):
        raise ValueError(f"camera is for {camera.height}x{camera.width} images, the crop is {n}x{n}")
    if background is not None and (_check_format(np.asarray(background), cfg) is not None
                                   or np.asarray(background).shape[:2] != (n, n)):
        raise ValueError(f"background must be a uint8 {n}x{n} grey or RGB crop of the empty scene, got "
                         f"{np.asarray(background).dtype} {np.asarray(background).shape}")
    gray = _grey(crop)
    if float(gray.std()) < cfg.blank_std:
        return _empty(cfg, VisionStatus.BLANK_FRAME, f"blank frame (grey-level std {gray.std():.2f})", crop=crop)
    gray = _blur(gray, cfg)
    all_edges = (cv2.Canny(gray, cfg.canny_low, cfg.canny_high, L2gradient=True) > 0).astype(np.uint8)
    edges = all_edges * filament_mask(camera, tip_xz, cfg).astype(np.uint8)
    if background is not None:
        edges = edges * foreground(gray, background, cfg).astype(np.uint8)
    edges = _remove_specks(edges, cfg.min_component_px)
    tip_uv = None if tip_xz is None else np.asarray(camera.A, np.float64)[:, :2] @ np.asarray(
        tip_xz, np.float64).reshape(2) + np.asarray(camera.A, np.float64)[:, 2]
    edges = _strand_component(edges, tip_uv, cfg)
    state = state_from_edges(edges)
    if int((state > 0).sum()) < cfg.min_rows:
        return _empty(cfg, VisionStatus.NO_FILAMENT, "no filament edges in view", crop=crop, all_edges=all_edges)
    A = np.asarray(camera.A, np.float64)
    low = np.nonzero(state > 0)[0][-1]
    u_low = float(state[low]) - 1.0
    v_bed = A[1, 0] * (u_low - A[0, 2]) / A[0, 0] + A[1, 2] if abs(A[0, 0]) > 1e-12 else A[1, 2]
    problem = _nozzle_problem(crop, tip_uv, cfg) or plausibility(state, edges, cfg, v_bed)
    if problem:
        res = _empty(cfg, VisionStatus.IMPLAUSIBLE, f"not a strand at the nozzle: {problem}", crop=crop,
                     all_edges=all_edges)
        return dataclasses.replace(res, edges=edges)
    return VisionResult(
        state=state,
        edges=edges,
        all_edges=all_edges,
        centre_image=centre_image_from_state(state, n),
        crop=crop,
        status=VisionStatus.OK,
    )


def extract_state(frame: np.ndarray, camera: Camera, tip_xz=None, cfg: VisionConfig = VisionConfig(),
                  background: np.ndarray | None = None) -> VisionResult:
    """Full camera path on a frame of `cfg.frame_height x cfg.frame_width` (see module docstring).

    camera: the calibrated `Camera` of the crop; tip_xz: nozzle tip (x, z) metres or None;
    background: a frame (or crop) of the empty scene, for static-background removal, or None.
    """
    bad = _check_format(frame, cfg)
    if bad is not None:
        return bad
    if frame.shape[:2] != (cfg.frame_height, cfg.frame_width):
        return _empty(
            cfg,
            VisionStatus.WRONG_SIZE,
            f"frame must be {cfg.frame_height}x{cfg.frame_width}, got {frame.shape[0]}x{frame.shape[1]}",
        )
    if background is not None and np.asarray(background).shape[:2] == frame.shape[:2]:
        background = cfg.crop.apply(np.asarray(background))
    return extract_state_from_crop(cfg.crop.apply(frame), camera, tip_xz, cfg, background)
