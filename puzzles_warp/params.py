"""ClipParams: every parameter of the augmentation, with the paper's defaults (section 4.1).

Where the paper gives no value (probabilities of the calibration modes and of rotation, coverage
thresholds, sigma of the angle noise, hole limit, patch schedule) the default is ours and the field's
docstring says so.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import InputError

MAX_VIEW_PIXELS = 1 << 24
"""Largest ``H x W`` of an output view: per-view pixel counts are float32 sums, exact up to 2**24."""

Prob = Annotated[float, Field(ge=0.0, le=1.0)]
Positive = Annotated[float, Field(gt=0.0, le=1.0e3)]
BoxScale = Annotated[float, Field(ge=0.01, le=1.0e3)]
"""A box's width over the largest fitting one. Boxes below 1 % would magnify a pixel past what
float32 cameras and the splat footprints handle (the upper bound of 1 is checked separately)."""


class ClipParams(BaseModel):
    """Parameters of one clip. Immutable, validated, JSON-serialisable (``model_dump(mode="json")``)."""

    # NaN and inf are never parameters (they would reach the kernels as broken cameras).
    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)

    # --- output -----------------------------------------------------------------------------
    num_views: Annotated[int, Field(ge=1, le=1024)] = 8
    """Number of views M in the clip (always exactly this many)."""

    resolution: tuple[Annotated[int, Field(ge=1, le=8192)], Annotated[int, Field(ge=1, le=8192)]] = (224, 224)
    """Output size ``(H, W)`` of every view; boxes take this aspect ratio. At most
    :data:`MAX_VIEW_PIXELS` pixels a view (the kernels' per-view counts are exact float32 sums)."""

    # --- ordered overlapping patches (paper 3.1) ----------------------------------------------
    box_scale: tuple[BoxScale, BoxScale] = (0.3, 0.9)
    """Box size range as a fraction of the largest box of the output aspect ratio that fits the
    source; sampled log-uniformly (small boxes zoom in, large ones zoom out): view 0's size exactly,
    later views' half the time near the earlier box they are placed by, within the IoU schedule.
    Ours: the paper gives no range."""

    iou_first: tuple[Prob, Prob] = (0.5, 0.8)
    """IoU range with an earlier box required of the second view; the range moves linearly to
    ``iou_last`` at the last view (high overlap first, then diversity). Ours."""

    iou_last: tuple[Prob, Prob] = (0.15, 0.4)
    """IoU range with an earlier box required of the last view. Ours."""

    min_valid_fraction: Prob = 0.5
    """Boxes prefer at least this fraction of valid depth; below it a box is taken only when no
    candidate reaches it (the best one is then used)."""

    box_candidates: Annotated[int, Field(ge=1, le=4096)] = 64
    """Candidate boxes drawn per view (rejection sampling, all candidates scored at once)."""

    # --- patch calibration --------------------------------------------------------------------
    fixed_intrinsics_prob: Prob = 0.7
    """Probability that a view uses fixed intrinsics (principal point at the image centre, focal
    fixed for the clip; the camera turns to the patch and dollies to its scale, and the view is
    resampled or rendered from that pose); otherwise varying intrinsics
    (crop and scale, paper eq. 2). The paper applies fixed intrinsics "more often" without a value."""

    fixed_focal_scale: Annotated[float, Field(ge=0.01, le=100.0)] | None = None
    """Focal of fixed-intrinsics views as a multiple of the source focal. ``None``: chosen so that
    the clip's first box is seen at its own scale (``W' / w_first``: view 0 needs no dolly, later
    views dolly in or out as their boxes shrink or grow); ``1.0`` is the paper's choice (source
    focal, unscaled)."""

    # --- camera motion: centroid rotation (paper eqs. 4-8) ------------------------------------
    rotation_prob: Prob = 0.5
    """Probability that a view (never the first) gets a centroid rotation. Ours."""

    theta_range_deg: tuple[Annotated[float, Field(ge=0.0, le=180.0)], Annotated[float, Field(ge=0.0, le=180.0)]] = (30.0, 90.0)
    """Rotation angle theta ~ U(theta_min, theta_max) + N(0, sigma^2), degrees (paper: [30, 90])."""

    theta_sigma_deg: Annotated[float, Field(ge=0.0, le=90.0)] = 5.0
    """Sigma of the Gaussian noise added to the angle, degrees. Ours: the paper gives none."""

    rotation_candidates: Annotated[int, Field(ge=1, le=256)] = 8
    """Candidate rotations scored per rotated view (one coverage launch for all)."""

    theta_valid_deg: Annotated[float, Field(ge=0.0, le=180.0)] = 100.0
    """Largest angle between a point's normal and its direction to the camera for FrontCov (paper: 100)."""

    min_front_cov: Prob = 0.5
    """A candidate rotation passes only with FrontCov at least this. Ours."""

    min_img_cov: Prob = 0.6
    """A candidate rotation passes only with ImgCov (fraction of patch points inside the view) at
    least this. Ours."""

    max_hole_fraction: Prob = 0.35
    """A rendered view with a larger fraction of empty (white) pixels drops its rotation (the paper
    discards it); an unrotated fixed-intrinsics view falls back to varying intrinsics. Counted
    where the view maps into itself before its 2D augmentation (``motion_hole_fraction``): what a
    roll or shift brings in from outside is the augmentation's, not the camera motion's."""

    coverage_samples: Annotated[int, Field(ge=2, le=64)] = 12
    """Patch points used for the centroid, the dolly depth and coverage: a grid of this many per side."""

    # --- rendering ----------------------------------------------------------------------------
    splat_radius: Annotated[int, Field(ge=0, le=8)] | None = None
    """Splat footprint radius in pixels for rendered views; ``None`` picks per view from its
    magnification so that a continuous surface leaves no gaps."""

    # --- Clips-to-Clips (paper 3.2, eq. 9) ----------------------------------------------------
    eta: Prob = 0.1
    """Validity: keep frames whose largest overlap with another frame exceeds eta (paper: 0.1)."""

    tau: Prob = 0.2
    """Cover set: neighbours with overlap >= tau count for the seed frame (paper: 0.2)."""

    rho: Prob = 0.7
    """Redundancy: drop a frame whose overlap with an earlier kept one reaches rho (paper: 0.7)."""

    overlap_depth_threshold: Positive | None = 0.1
    """Depth agreement threshold of the overlap matrix (eq. 9's tau), in depth units; ``None``
    counts frustum inclusion only. Ours: the paper calls it scene dependent."""

    overlap_stride: Annotated[int, Field(ge=1, le=64)] | None = None
    """Overlap matrix on every n-th source row and column, for speed. ``None``: the largest n with
    ``n / min(H, W) <= 0.01`` (4 for 640x480): a region's edge moves the sampled fraction by less
    than one grid step, so the matrix stays within 0.01 of n = 1."""

    # --- 2D augmentation (paper appendix), made pose-consistent --------------------------------
    affine_prob: Prob = 1.0
    """Probability of the affine augmentation per view (the paper applies RandomAffine to all)."""

    affine_rotation_deg: Annotated[float, Field(ge=0.0, le=180.0)] = 45.0
    """In-plane rotation up to +-this, realised as a camera roll (paper: 45)."""

    affine_shift: Annotated[float, Field(ge=0.0, le=1.0)] = 0.2
    """Shift up to this fraction of the image size, realised as a principal-point shift (paper: 0.2)."""

    affine_scale: tuple[Annotated[float, Field(ge=0.05, le=4.0)], Annotated[float, Field(ge=0.05, le=4.0)]] = (0.8, 1.0)
    """Scale range, realised as a focal change (paper: [0.8, 1.0])."""

    perspective_prob: Prob = 0.1
    """Probability of the perspective augmentation ("low" in the paper; the value is ours)."""

    perspective_distortion: Annotated[float, Field(ge=0.0, le=1.0)] = 0.1
    """Perspective distortion scale (paper: 0.1), realised as a small camera rotation's homography:
    the tilt is solved so that the image corners move as far as torchvision's RandomPerspective
    allows, ``u * scale * W'/2`` in x and ``* H'/2`` in y at most, ``u`` uniform. (A tilt also zooms
    the image centre a little: up to ~6 % for long focals at the paper's 0.1.)"""

    def model_copy(self, *, update: dict[str, Any] | None = None, deep: bool = False) -> "ClipParams":
        """A copy with ``update`` applied, **validated** like a new instance (pydantic's own
        ``model_copy`` skips validation, and an invalid copy would fail deep inside planning).

        Raises:
            InputError: naming the offending field.
        """
        if not update:
            return super().model_copy(deep=deep)
        return type(self).parse({**self.model_dump(), **update})

    @property
    def output_pixels(self) -> int:
        """Output pixels of one clip: ``num_views x H x W`` (what its memory and body grow with)."""
        return self.num_views * self.resolution[0] * self.resolution[1]

    @field_validator("*", mode="before")
    @classmethod
    def _numbers_only(cls, value: Any) -> Any:
        # Every field is a number (or a pair of numbers): pydantic's lax mode would read true as 1
        # and "8" as 8, which hides a client's mistake instead of naming it.
        items = value if isinstance(value, (list, tuple)) else (value,)
        bad = next((x for x in items if isinstance(x, (bool, str, bytes))), None)
        if bad is not None:
            raise ValueError(f"must be a number, got {type(bad).__name__}")
        return value

    @field_validator("box_scale", "iou_first", "iou_last", "theta_range_deg", "affine_scale")
    @classmethod
    def _ordered_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if lo > hi:
            raise ValueError(f"lower bound {lo} exceeds upper bound {hi}")
        return value

    @field_validator("resolution")
    @classmethod
    def _view_pixels(cls, value: tuple[int, int]) -> tuple[int, int]:
        if value[0] * value[1] > MAX_VIEW_PIXELS:
            raise ValueError(f"{value[0]}x{value[1]} is {value[0] * value[1]} pixels a view, over 2**24 = {MAX_VIEW_PIXELS}")
        return value

    @field_validator("box_scale")
    @classmethod
    def _box_inside(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[1] > 1.0:
            raise ValueError("boxes larger than the source (upper bound > 1) are not supported")
        return value

    @classmethod
    def parse(cls, data: "ClipParams | dict[str, Any] | None") -> "ClipParams":
        """Build from a dict (JSON), passing instances through; errors become ``InputError``."""
        if data is None:
            return cls()
        if isinstance(data, cls):
            return data
        if not isinstance(data, dict):
            raise InputError(f"params must be an object, got {type(data).__name__}", "params")
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(p) for p in err.get("loc", ()))
            msg = err["msg"].removeprefix("Value error, ")
            raise InputError(f"{loc or 'params'}: {msg}", f"params.{loc}" if loc else "params") from None
