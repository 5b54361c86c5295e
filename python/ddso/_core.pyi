"""Type stubs for ``ddso._core``, the Rust extension (thin pyo3 bindings over ddso-core).

Hand-written; ``tests/test_stubs.py`` checks that every public name and every ``Settings`` field
of the compiled module is declared here.
"""

from typing import Any, TypedDict

import numpy as np
import numpy.typing as npt

__version__: str

class DdsoError(Exception):
    """Base class of the errors a caller can cause and handle (bad input, files, state)."""

class InvalidInput(DdsoError):
    """An argument is malformed (shape, dtype, NaN, range)."""

class CalibrationError(DdsoError):
    """Camera intrinsics are invalid or do not match the images."""

class DatasetError(DdsoError):
    """A dataset's files are missing, malformed or inconsistent."""

class ModelError(DdsoError):
    """A learned model cannot be loaded or has the wrong shape."""

class TrackerStateError(DdsoError):
    """The call is not valid in the object's current state."""

class NumericalError(DdsoError):
    """A numerical step of the core failed."""

class InternalError(RuntimeError):
    """A bug in ddso (a panic in the core, caught), not a problem with the input: please report
    it. Not a ``DdsoError``, so ``except DdsoError`` does not hide it."""

ROTATION_TOLERANCE: float
"""How far a matrix given as a rotation may be from orthonormal (``max |RᵀR − I|``); the nearest
rotation is used."""

Image = npt.NDArray[Any]
"""A 2-D grayscale image: uint8, uint16 (scaled by 1/257), or float32/float64 in 0..255 units."""

class Camera:
    """Pinhole camera intrinsics for images of ``width × height`` pixels (pixel centres at integer
    coordinates; pyramid level l has ``f / 2^l`` and ``(c + 0.5) / 2^l − 0.5``)."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> None: ...
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def K(self) -> npt.NDArray[np.float64]:
        """The 3×3 intrinsics matrix."""
    def at_level(self, level: int) -> Camera:
        """The camera of pyramid level ``level``."""
    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The camera for the crop window at (x0, y0) of size width × height."""
    def resized(self, width: int, height: int) -> Camera:
        """The camera for the image resized to width × height."""
    def project(self, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """(N, 3) camera-frame points to (N, 2) pixels; NaN behind the camera."""
    def back_project(self, pixels: npt.NDArray[np.float64], depths: list[float]) -> npt.NDArray[np.float64]:
        """(N, 2) pixels with (N,) depths along the optical axis to (N, 3) points."""
    def __eq__(self, other: object) -> bool: ...

class Undistorter:
    """Rectifies frames of a distorted camera to a pinhole camera. ``model``: ``"radtan"``
    (k1 k2 p1 p2 [k3]), ``"fov"`` (omega, radians), ``"equidistant"`` (k1 k2 k3 k4) or
    ``"pinhole"``. The output is ``output`` when given, else the widest pinhole view of
    ``output_size`` (default: the input size) whose every pixel sees the stored image."""

    def __init__(
        self,
        camera: Camera,
        model: str,
        params: list[float],
        output: Camera | None = None,
        output_size: tuple[int, int] | None = None,
    ) -> None: ...
    @property
    def input_camera(self) -> Camera:
        """The camera of the stored (distorted) images."""
    @property
    def camera(self) -> Camera:
        """The pinhole camera of the rectified images."""
    @property
    def model(self) -> str: ...
    @property
    def params(self) -> list[float]: ...
    @property
    def coverage(self) -> float:
        """Fraction of rectified pixels that see the stored image."""
    def __call__(self, image: Image) -> npt.NDArray[np.float32]:
        """The rectified (H, W) float32 image of a stored frame."""
    def map(self) -> npt.NDArray[np.float32]:
        """(H, W, 2): the stored-image (u, v) each rectified pixel samples."""
    def distort(self, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """(N, 2) ideal normalized coordinates to distorted ones."""
    def undistort(self, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """(N, 2) distorted normalized coordinates to ideal ones; NaN where not invertible."""

class Settings:
    """Every tunable number of the tracker, with DSO's defaults. Fields are read and written as
    attributes; assignments are type-checked, ranges are checked when a tracker is built."""

    def __init__(self, **kwargs: Any) -> None: ...
    huber_threshold: float
    """Huber threshold of the photometric residual (intensity units)."""
    gradient_weight_c: float
    """Constant c of the gradient weight c²/(c² + |∇I|²)."""
    clipping_intensity: float
    """Intensities at or above this are taken as clipped (overexposed): not selected for the map,
    and left out of the window's and the frame tracker's residuals like samples outside the image
    (the initializer ignores it). With a photometric calibration it is a raw 8-bit value.
    ``inf`` (the default) keeps them; try 250 for footage with blown-out highlights."""
    dark_frame_threshold: float
    """A frame whose 99th-percentile intensity (times the gain in use) is below this is
    brightened, its exposure multiplied by the same gain so that the brightness model stays
    exact (the photometric thresholds are absolute grey levels tuned for well-exposed frames).
    The gain is held while the frames stay in range. 0 turns it off."""
    dark_frame_target: float
    """The 99th-percentile intensity a new gain lifts a dark frame to."""
    dark_frame_max_gain: float
    """The largest gain a dark frame is brightened by."""
    dark_frame_max_noise: float
    """A dark frame is brightened no further than to this noise (grey levels, estimated from the
    frame): the thresholds were tuned on frames with 1-3 (0: no cap)."""
    candidates_per_keyframe: int
    """Points selected per new keyframe (candidates for activation)."""
    selection_gradient_add: float
    """Added to a region's median gradient to form its selection threshold."""
    selection_level_downweight: float
    """Selection threshold factor per coarser level."""
    pyramid_levels: int
    """Largest number of pyramid levels used (the image size may allow fewer)."""
    tracker_iterations: list[int]
    """Gauss-Newton/LM iterations per level of the frame tracker (finest → coarsest)."""
    tracker_lambda_initial: float
    """Initial Levenberg-Marquardt damping λ of the tracker."""
    tracker_lambda_accept: float
    """λ factor after an accepted step."""
    tracker_lambda_reject: float
    """λ factor after a rejected step."""
    tracker_cutoff: float
    """Residuals above this (intensity units) count as saturated in the tracker."""
    tracker_saturation_fraction: float
    """If more than this fraction saturates, the cutoff is doubled for the level."""
    tracker_convergence: float
    """Stop iterating when the (conditioned) increment is smaller than this."""
    retrack_threshold: float
    """A hypothesis is accepted when its RMSE is below this factor times the last frame's."""
    prior_check_constant_motion: bool
    """With a pose prior, DSO's constant-motion hypothesis is still tracked and the better of the two kept, even when the prior's result is already good enough: a prior that is wrong but plausible must not win by being first."""
    prior_check_margin: float
    """... but replaces a prior's good-enough result only with an RMSE below this factor times the prior's (a near tie is both starts reaching the same minimum)."""
    prior_agreement_rotation_deg: float
    """The check is skipped when the prior agrees with constant motion: rotations within this angle (degrees) ..."""
    prior_agreement_translation: float
    """... and translations within this fraction of the last inter-frame motion's length."""
    rotation_hypothesis_delta: float
    """Size of the small rotations among DSO's fallback hypotheses (quaternion components)."""
    scale_translation: float
    """Conditioning scale of translations in the solvers."""
    scale_rotation: float
    """Conditioning scale of rotations."""
    scale_affine_a: float
    """Conditioning scale of the affine brightness a."""
    scale_affine_b: float
    """Conditioning scale of the affine brightness b."""
    lost_saturated_fraction: float
    """Tracking is lost when more than this fraction of the finest level's residuals saturate at the base cutoff, for the best hypothesis (a frame of noise, a blackout)."""
    lost_rmse_factor: float
    """... or when the best RMSE exceeds this factor times the reference RMSE …"""
    lost_rmse_floor: float
    """... and this absolute RMSE (intensity units)."""
    lost_min_points: int
    """Fewer reference points than this visible in the new frame also means lost."""
    tracker_affine_prior_a: float
    """Weight of the prior pulling the tracker's affine a toward its initial value (0 = none)."""
    tracker_affine_prior_b: float
    """Weight of the prior pulling the tracker's affine b toward its initial value."""
    rotation_only_max_rmse: float
    """Frames before the map exists are posed by a rotation-only alignment to the frame before
    when its robust RMSE is at most this (intensity units): a camera turning on the spot still
    gets rotation-correct poses. 0 switches it off."""
    rotation_only_refuse_ratio: float
    """No map is made while a rotation alone explains the current frame from the initializer's
    first one within this factor of the initializer's RMSE (0: no such check)."""
    premap_retrack_frames: int
    """Frames of the initializer's failed attempts (at most this many, the newest before its
    successful one) are kept and, once the map exists, tracked against its first keyframe from
    the newest back, so that they get full poses in the map (0: they keep rotation-only or
    prior-chain poses)."""
    init_points: int
    """Points of the initializer's first frame (level 0; coarser levels get fewer)."""
    init_iterations: list[int]
    """Gauss-Newton iterations per level of the initializer (finest → coarsest)."""
    init_snap_energy: float
    """The initializer has enough parallax ("snaps") when its regularizer `α_w (Σ(ρ − 1)² + N|t|²)` would exceed this times N (DSO's α_k = 2.5²)."""
    init_snap_flow: float
    """… and it keeps its depths from then on once the median translational flow (pixels, at the 640×480 scale) reaches this; before, each frame starts again from flat depth."""
    init_frames_after_snap: int
    """Frames tracked after snapping before the window is started …"""
    init_min_flow: float
    """… and the median translational flow (pixels, at the 640×480 scale) the depths must be triangulated from by then (DSO asks for none; with 20 the shared 7-Scenes map came at frame 25, DSO's at 15, for no fewer wrong starts in ``bench_starts.py``)."""
    init_min_flow_triangulated: float
    """The same when the depths were triangulated along the prior's epipolar lines (DDSO)."""
    init_triangulate_with_prior: bool
    """With a pose prior, triangulate the first frame's points along the epipolar lines of the prior's poses instead of waiting for the regularized alignment to snap (DDSO)."""
    init_velocity_start_deg: float
    """Without a prior, a frame whose predecessor turned by more than this (degrees) is also aligned from the last pose turned by the last rotation, and the better start kept (0: never, the default; 1 helps cameras turning 2-3° per frame, see README)."""
    init_frames_after_triangulation: int
    """Frames tracked after triangulating before the window is started."""
    init_max_flow_jump: float
    """After snapping, a frame whose translational flow grows more than this many times faster than its median rate since the snap (per second, and by more than twice ``init_snap_flow``) puts the initialization in doubt: it starts again from that frame instead of making a map."""
    init_direction_starts: bool
    """When the initializer is done (without the prior's triangulation), align its last frame again from flat depth along 26 translation directions and keep a solution that explains that frame clearly better and the earlier frames as well: over short, rotation-rich baselines the carried alignment can settle on a wrong translation direction whose map then drifts in rotation."""
    init_direction_max_deferrals: int
    """When that second guess finds two acceptable directions more than 45° apart within 1 % in RMSE, the frame cannot tell the direction: initialize on, at most this many frames (0: never wait)."""
    init_regularization_unsnapped: float
    """Weight holding inverse depths at 1 and translation at 0 before snapping (DSO's α_w)."""
    init_regularization_snapped: float
    """Weight pulling inverse depths toward their neighbours' after snapping."""
    init_outlier_energy: float
    """Pattern energy above which an initializer point is an outlier."""
    init_max_rmse: float
    """The initializer restarts when its finest-level RMSE exceeds this."""
    init_max_noise: float
    """A frame noisier than this (grey levels, Immerkær's estimate) does not start the initializer."""
    init_rmse_keyframe2: float
    """The map restarts when the window RMSE after the 2nd keyframe exceeds this …"""
    init_rmse_keyframe3: float
    """… after the 3rd …"""
    init_rmse_keyframe4: float
    """… after the 4th."""
    init_depth_prior: float
    """Weight of the prior holding the initializer's inverse depths in the first window optimizations."""
    init_affine_prior_a: float
    """Weight of the priors on the keyframes' affine brightness toward 0 while the map is young (the first 4 keyframes): keeps it from running away on hard starts."""
    init_affine_prior_b: float
    """Same for the offset b."""
    window_min_keyframes: int
    """Fewest keyframes kept in the window."""
    window_max_keyframes: int
    """Most keyframes in the window."""
    keyframe_translation_weight: float
    """Keyframe weight of the translational optical flow, × (w + h) of 640×480 over the image's (w + h)."""
    keyframe_flow_weight: float
    """Keyframe weight of the full optical flow (same scaling)."""
    keyframe_affine_weight: float
    """Keyframe weight of |log| of the brightness ratio to the reference."""
    keyframe_density: float
    """Multiplies the three weights above (more keyframes when larger)."""
    keyframe_rmse_factor: float
    """A keyframe also when the tracking RMSE exceeds this factor times the first RMSE against the reference."""
    marginalize_min_points_fraction: float
    """Marginalize a keyframe when fewer than this fraction of its points remain."""
    marginalize_max_log_affine: float
    """… or when its brightness differs from the newest keyframe's by more than this |log|."""
    window_iterations: int
    """Gauss-Newton iterations of the window optimization per keyframe."""
    window_lambda: float
    """Initial Levenberg-Marquardt λ of the window optimization."""
    window_convergence_energy: float
    """The window optimization stops when a step changes the energy by less than this fraction."""
    affine_prior_a: float
    """Weight of the prior pulling each keyframe's affine a toward 0."""
    affine_prior_b: float
    """Weight of the prior pulling each keyframe's affine b toward 0."""
    marginalization_weight: float
    """Factor on the information of the points marginalized into the window's prior (1: as
    linearized, DSO's way; 0: the prior keeps none, so the window forgets what it marginalized,
    which measured more accurate on real frames and less on rendered ones)."""
    marginalization_forgetting: float
    """Factor in [0, 1] on the marginalization prior each time a keyframe leaves the window, before the keyframe is folded in: old information fades geometrically (1 = DSO's way). With 0.5 the shared 7-Scenes sequence's five-start mean APE went from 0.119 to 0.050 m and KITTI 00's from 0.529 to 0.542 m."""
    anchor_prior: float
    """Weight holding the first keyframe of a map at its pose (fixes the world frame)."""
    sparse_min_keyframes: int
    """Use faer's sparse Cholesky for the reduced system from this many keyframes on."""
    optimize_intrinsics: bool
    """Optimize fx, fy, cx, cy in the window as well."""
    active_points: int
    """Active points kept in the window."""
    trace_step: float
    """Epipolar search step in pixels."""
    trace_max_steps: int
    """Most steps of the epipolar search."""
    trace_max_search: float
    """Longest epipolar search, as a fraction of (w + h), while the depth is unknown."""
    trace_slack_interval: float
    """Intervals shorter than this (pixels) are not searched again."""
    trace_min_improvement: float
    """A search must promise to shrink the interval by this factor."""
    trace_gauss_newton_steps: int
    """Gauss-Newton steps along the epipolar line."""
    trace_outlier_energy: float
    """Energy per pattern pixel above which a trace is an outlier (DSO: 12²)."""
    activation_min_quality: float
    """Activation needs a match quality (second-best / best energy) above this."""
    activation_max_pixel_interval: float
    """… and an epipolar uncertainty below this many pixels."""
    activation_iterations: int
    """Gauss-Newton iterations on a candidate's depth at activation."""
    activation_min_idepth_hessian: float
    """Activation needs at least this inverse-depth Hessian."""
    map_min_idepth_hessian: float
    """Marginalized points need at least this inverse-depth Hessian to enter the map."""
    outlier_quantile: float
    """Quantile of a new keyframe's residual energies that sets its outlier threshold."""
    outlier_factor: float
    """Factor on that quantile's RMS."""
    outlier_constant: float
    """Constant mixed half-half with it (RMS units)."""
    keep_map: bool
    """Keep marginalized points as the map (point cloud)."""
    map_max_points: int
    """Most map points kept (0 = no limit); the oldest are dropped first."""
    loop_closure: bool
    """Recognize revisited places among the keyframes that left the window and correct the trajectory with a Sim(3) pose graph."""
    loop_min_keyframe_gap: int
    """A loop candidate must be at least this many keyframes older than the new keyframe."""
    loop_min_inliers: int
    """Geometric inliers (3D–3D matches reprojecting within 3 px in both keyframes) a loop needs."""
    loop_place_min_shift: float
    """A keyframe becomes a place (described, looked up, a candidate later) only if its view moved at least this far from the places nearest it in time: the RMS image displacement of its points, over the image diagonal."""
    keep_keyframe_images: bool
    """Keep each keyframe's level-0 image (2 bytes per pixel) for the offline global refinement."""
    refinement_reassociation_span: int
    """The refinement offers each point the keyframes within this many of its host as new observations (0: off)."""
    refinement_vignetting: bool
    """Without a calibrated vignette, the refinement first estimates a radial one from the map and divides it out."""
    online_vignetting: bool
    """Without a calibrated vignette, estimate a radial one online from the points that leave the window (the refinement's estimator) and divide it out of every later frame once it is accepted (a darkening to 0.97 or less at the corners); a given calibration is kept; the offline refinement starts its own estimate from it. On by default."""
    online_vignetting_keyframes: int
    """Keyframes whose points must be in before the online vignetting estimate (tried again at 2× and 4× while refused)."""
    threads: int
    """Worker threads for residual and Hessian accumulation (0 = one per core)."""
    concurrent_mapping: bool
    """Run the window work on a mapping thread while the next frames are tracked (not deterministic)."""
    mapping_wait_score: float
    """With concurrent mapping: while the mapping thread is still on a keyframe, a frame asking for
    one is queued as a keyframe candidate (and tracking goes on) while its keyframe score (1: a
    keyframe is due) and the score the next frame reaches at the same motion are at most this;
    otherwise tracking waits for the mapper (1: always waits, the default)."""
    seed: int
    """Seed of the pixel selector's random directions."""
    def validate(self) -> None:
        """Check every value's range; raises InvalidInput naming the first bad field."""
    @staticmethod
    def fields() -> dict[str, str]:
        """``{name: documentation}`` of every field."""
    def to_dict(self) -> dict[str, Any]:
        """``{name: value}`` of every field."""
    @staticmethod
    def from_dict(d: dict[str, Any]) -> Settings:
        """Settings from a ``{name: value}`` mapping (unknown names raise InvalidInput)."""
    def copy(self) -> Settings: ...

class Pyramid:
    """An image pyramid with central-difference gradients."""

    def __init__(self, image: Image, max_levels: int = 5) -> None: ...
    @staticmethod
    def level_count(width: int, height: int, max_levels: int = 5) -> int:
        """Number of levels an image of width × height gets."""
    def __len__(self) -> int: ...
    def image(self, level: int) -> npt.NDArray[np.float32]:
        """Intensity of a level, (h, w)."""
    def level(self, level: int) -> npt.NDArray[np.float32]:
        """Intensity and gradients of a level, (h, w, 3): [I, dI/dx, dI/dy]."""
    def sample(self, level: int, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Bilinear samples of [I, dI/dx, dI/dy] at (N, 2) points; NaN outside."""

class Resampler:
    """A planned resampling of one camera's frames onto a small grid: ``pool_x × pool_y`` block
    means, then separable bilinear sampling of output pixel (i, j) at pooled
    ``(scale_x·i + offset_x, scale_y·j + offset_y)``, edge- or zero-padded (TrajNet's input;
    see ``ddso.priors.CanonicalWarp.resampler``)."""

    def __init__(self, source_width: int, source_height: int, pool_x: int, pool_y: int, width: int, height: int,
                 scale_x: float, offset_x: float, scale_y: float, offset_y: float, padding: str = "edge") -> None: ...
    def __call__(self, image: npt.NDArray[np.uint8] | npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The resampled frame, (height, width); the frame is (source_height, source_width)."""
    @property
    def size(self) -> tuple[int, int]:
        """Output size, (width, height)."""

class DarkFrameGain:
    """The gain dark frames are brightened by, held from frame to frame: when a frame's
    99th-percentile intensity times the gain in use falls below ``threshold``, the gain becomes
    ``target / percentile`` (at most ``max_gain``, and at most what keeps the frame's estimated
    noise below ``max_noise`` grey levels; 1 once frames are bright enough by themselves). The
    tracker's rule (the ``dark_frame_*`` settings); ``TrajNetPrior`` applies it to its input."""

    def __init__(self, threshold: float | None = None, target: float | None = None, max_gain: float | None = None,
                 max_noise: float | None = None) -> None:
        """Each ``None`` takes the default of its ``dark_frame_*`` setting (128, 200, 8, 4); values
        out of the settings' ranges raise :class:`InvalidInput`."""
    def update(self, image: npt.NDArray[np.uint8] | npt.NDArray[np.float32]) -> float:
        """The gain for the next frame (2-D, 0..255 units)."""
    def reset(self) -> None:
        """Start again at gain 1."""

def so3_exp(omega: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation matrix of a rotation vector (3,)."""
def so3_log(rotation: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation vector (angle ≤ π) of a 3×3 rotation."""
def se3_exp(xi: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """4×4 pose of a twist (ρ, ω) (6,), translation part first."""
def se3_log(pose: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Twist (ρ, ω) of a 4×4 rigid pose."""
def se3_adjoint(pose: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """6×6 adjoint of a 4×4 rigid pose."""
def sim3_exp(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """4×4 similarity of (ρ, ω, σ) (7,), σ = ln(scale)."""
def sim3_log(transform: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(ρ, ω, σ) of a 4×4 similarity."""
def sim3_adjoint(transform: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """7×7 adjoint of a 4×4 similarity."""

def select_pixels(image: Image, n: int = 2000, seed: int = 0, settings: Settings | dict[str, Any] | None = None) -> npt.NDArray[np.float32]:
    """About ``n`` well-spread high-gradient pixels: (N, 3) float32 of x, y, block kind (1, 2, 4)."""

class FrameTrackResult(TypedDict):
    pose: npt.NDArray[np.float64]
    affine: tuple[float, float]
    rmse: list[float]
    iterations: list[int]
    points: list[int]
    saturated_fraction: float
    flow: tuple[float, float, float]
    hypothesis: int
    tried: int
    lost: bool

class FrameTracker:
    """A standalone coarse-to-fine frame tracker (for testing and research)."""

    def __init__(self, camera: Camera, settings: Settings | dict[str, Any] | None = None) -> None: ...
    def set_reference(self, image: Image, points: npt.NDArray[np.float64], affine: tuple[float, float] = (0.0, 0.0), exposure: float = 1.0) -> None:
        """The reference keyframe: image and (N, 3) ``u, v, inverse_depth`` (or (N, 4) with weights)."""
    def reference_points(self) -> list[int]:
        """Reference pixels per pyramid level."""
    def track(self, image: Image, prior: npt.NDArray[np.float64] | None = None, exposure: float = 1.0,
              hypotheses: list[npt.NDArray[np.float64]] | None = None) -> FrameTrackResult:
        """Track the next frame (``prior``: 4×4 T_t,t-1; ``hypotheses``: explicit T_frame_ref)."""

class OdometryResult(TypedDict):
    index: int
    status: str
    is_keyframe: bool
    pose: npt.NDArray[np.float64] | None
    rmse: float
    hypothesis: int
    tried: int
    active_points: int
    keyframes_in_window: int

class Odometry:
    """Monocular DSO with optional relative-pose priors; ``ddso.Tracker`` wraps it."""

    def __init__(self, camera: Camera, settings: Settings | dict[str, Any] | None = None,
                 inverse_response: list[float] | None = None, vignette: Image | None = None) -> None:
        """``inverse_response`` (256 values) and ``vignette`` ((H, W), the camera's size): a
        photometric calibration undone on every frame."""
    @property
    def camera(self) -> Camera: ...
    @property
    def settings(self) -> Settings: ...
    def check_frame(self, width: int, height: int, timestamp: float, exposure: float | None = None) -> None:
        """Raise what :meth:`track` would raise for a frame of this size, timestamp and exposure,
        without tracking it."""
    def track(self, image: Image, timestamp: float, exposure: float | None = None, prior: npt.NDArray[np.float64] | None = None) -> OdometryResult:
        """Track the next frame. A refused frame leaves the odometry unchanged; after an
        ``InternalError`` frames are refused until :meth:`reset`. Calls from several threads
        are serialized."""
    def reset(self) -> None:
        """Forget everything."""
    def flush(self) -> None:
        """Wait until the mapping thread (and the loop-closure thread) have finished every queued frame (concurrent mapping)."""
    def trajectory(self) -> dict[str, Any]:
        """Every frame: ``index``, ``timestamp``, ``pose`` (N, 4, 4 camera-to-world, NaN where unknown),
        ``status``, ``is_keyframe``, ``segment``, ``from_initializer``."""
    def keyframes(self) -> dict[str, Any]:
        """``id``, ``frame_index``, ``timestamp``, ``pose`` (K, 4, 4) of the keyframes."""
    def point_cloud(self, include_active: bool = True) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32]]:
        """World points (N, 3) and intensities (N,)."""
    def map_points(self, include_active: bool = True, include_map: bool = True, wait: bool = True) -> dict[str, npt.NDArray[Any]] | None:
        """The points of :meth:`point_cloud` with their provenance: ``position`` (N, 3),
        ``intensity`` (N,), ``keyframe`` (N,; host keyframe id), ``segment`` (N,), ``pixel``
        (N, 2; host pixel), ``idepth`` (N,; inverse depth in the host) and ``observers`` (N, 8;
        ids of the other keyframes where the point was an inlier when it left the window, -1
        padded). ``include_map=False``: the window's active points only. ``wait=False``:
        ``None`` instead of waiting while the mapping thread works."""
    def loops(self) -> tuple[list[dict[str, Any]], int]:
        """Loops closed so far (dicts: ``query_frame``, ``candidate_frame``, ``query_keyframe``,
        ``candidate_keyframe``, ``inliers``, ``photometric_ratio``, ``scale``, ``cost_before``,
        ``cost_after``) and the number of refused candidates."""
    def refinement(self) -> Refinement:
        """The offline global refinement over every keyframe so far and the map's points (waits
        for the mapping thread); needs ``keep_keyframe_images`` from the start of the run."""
    def stats(self) -> dict[str, Any]:
        """Counters and cumulative seconds per stage; ``mapping_seconds`` and
        ``mapping_wait_seconds``: the mapping thread's working time and the time the tracking side
        waited for it (concurrent mapping); ``online_vignetting_at_corner``: the vignetting estimated
        online and divided out of the frames since (its value at the corners), or None."""

class Refinement:
    """A photometric bundle adjustment over every keyframe of a run and its map's points, made
    by :meth:`Odometry.refinement`: :meth:`step` until ``done``, then :meth:`finish`."""

    @property
    def size(self) -> tuple[int, int]:
        """``(keyframes, points)`` in the problem."""
    def step(self) -> dict[str, Any]:
        """One Levenberg-Marquardt iteration: ``iteration``, ``energy_before``, ``energy_after``,
        ``accepted``, ``done``."""
    def finish(self) -> dict[str, Any]:
        """End it (each segment put in the lowest photometric state it passed through; one that
        never went below its start is put back): ``iterations``, ``segments``, ``keyframes``, ``points``, ``residuals``, ``rejected_residuals``,
        ``initial_photometric_energy``, ``final_photometric_energy``, ``reverted_segments``,
        ``vignetting_at_corner`` (float or None)."""
    def vignette(self) -> np.ndarray | None:
        """The vignetting estimated and divided out (float32, the camera's size), or None."""
    def trajectory(self) -> dict[str, Any]:
        """Every frame with its keyframe refined, as :meth:`Odometry.trajectory`."""
    def keyframes(self) -> dict[str, Any]:
        """``id`` (K,) and ``pose`` (K, 4, 4 camera-to-world) of the refined keyframes."""
    def point_cloud(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32]]:
        """Refined world points (N, 3) and intensities (N,)."""
