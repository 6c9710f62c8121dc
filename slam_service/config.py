"""Configuration: one typed pydantic model tree with documented defaults (DESIGN.md, Layers).

Loaded from YAML by the CLI / service and written back resolved (``DIR/config.yaml``), so that file
holds every tunable a run used; nothing else reads configuration, and nothing here has logic beyond
validation. The tree::

    features                 detection (DetectorConfig)
    tracking                 frame-to-local-map tracking and keyframes, shared by every sensor
      mono                   KLT tracks and triangulation (MonoConfig)
        init                 two-view initialisation (TwoViewConfig)
      stereo                 left-right matching (StereoConfig)
        descriptor           ORB-SLAM's descriptor + SAD matcher (StereoMatchConfig)
        klt                  Lucas-Kanade along the rows (StereoKltConfig)
      rgbd                   depth reading and its noise model (RgbdConfig)
    backend                  the online iSAM2 window (BackendConfig)
      bundle_adjustment      the final global bundle adjustment
      imu                    IMU preintegration noise and priors (ImuConfig)
      odometry               wheel-odometry noise (OdometryConfig)
      gps                    GPS robust kernel (GpsConfig)

Names of an older, flat ``tracking`` (``mono_max_tracks``, ``stereo_matcher``, ...) and the root's
``rgbd_depth_noise`` are still read, with a FutureWarning naming the field that replaced each
(``_moved_fields``); giving both an old name and its new field is an error.

One module on purpose, though over 500 lines: the whole configuration tree, every tunable with its
default, reads in one file.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

DetectorName = Literal["harris", "harris-multiscale", "sift", "orb"]
DescriptorName = Literal["orb", "sift"]


class _Strict(BaseModel):
    # Unknown keys are errors, so a typo in a config file is reported, not silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True)


class DetectorConfig(_Strict):
    """Feature detection (notes 7.1): which detector, how many features, how they are spread."""

    name: DetectorName = Field(
        "harris", description="harris | harris-multiscale | sift | orb (benchmarks/RESULTS.md compares them)"
    )
    max_features: int = Field(1000, ge=1, le=100_000, description="features kept per image after bucketing")
    grid_cols: int = Field(8, ge=1, le=64, description="bucketing grid columns")
    grid_rows: int = Field(6, ge=1, le=64, description="bucketing grid rows")
    descriptor: DescriptorName = Field("orb", description="descriptor computed at Harris corners")
    harris_k: float = Field(0.04, gt=0.0, lt=0.25, description="k of R = det M - k trace^2 M")
    harris_threshold: float = Field(0.001, gt=0.0, lt=1.0, description="response threshold / max response")
    orb_levels: int = Field(8, ge=1, le=16, description="ORB pyramid levels")
    orb_scale_factor: float = Field(
        1.2, gt=1.0, le=2.0, description="ORB pyramid scale factor (also the stereo matcher's octave scale)"
    )
    orb_fast_threshold: int = Field(12, ge=1, le=100, description="FAST threshold of ORB")


# --- tracking: the monocular tracker (frontend/mono.py, frontend/initialization.py) -------------------


class TwoViewConfig(_Strict):
    """Two-view initialisation of a monocular map (notes 7.2.1, 7.3; defaults: ORB-SLAM's Initializer
    except where a description says otherwise)."""

    sigma_px: float = Field(
        1.0,
        gt=0.0,
        allow_inf_nan=False,
        description="error scale [px] of the chi2 scores and the default thresholds; the transfer and "
        "epipolar errors hold the noise of both keypoints, so about twice the keypoint noise",
    )
    essential_threshold_px: float | None = Field(
        None, gt=0.0, description="RANSAC inlier bound of E (None: sigma sqrt(3.841), the 95 % 1-dof bound)"
    )
    homography_threshold_px: float | None = Field(
        None, gt=0.0, description="RANSAC inlier bound of H (None: sigma sqrt(5.991), the 95 % 2-dof bound)"
    )
    rh_threshold: float = Field(
        0.5,
        gt=0.0,
        lt=1.0,
        description="the homography is chosen when S_H / (S_H + S_F) exceeds this (ORB-SLAM3's "
        "TwoViewReconstruction; the paper's 0.45 takes H for rotating views of a non-planar scene when "
        "precise KLT tracks let both models explain nearly every point)",
    )
    min_parallax_deg: float = Field(
        1.0, ge=0.0, lt=90.0, description="a triangulated point with less parallax is rejected"
    )
    min_median_parallax_deg: float = Field(
        1.0, ge=0.0, lt=90.0, description="the median parallax of the model's inliers must reach this"
    )
    max_reprojection_px: float | None = Field(
        None, gt=0.0, description="per-view reprojection bound of a kept point (None: sigma sqrt(5.991))"
    )
    min_points: int = Field(50, ge=1, description="kept points needed for success")
    ambiguity_ratio: float = Field(
        0.75,
        gt=0.0,
        le=1.0,
        description="a homography decomposition wins only if the runner-up keeps fewer than this share of "
        "its points",
    )
    confidence: float = Field(0.999, gt=0.0, lt=1.0, description="RANSAC confidence of E and H")
    max_iterations: int = Field(2000, ge=1, description="RANSAC iterations at most")
    method: Literal["opencv", "pycolmap"] = Field(
        "pycolmap", description="essential-matrix estimator: pycolmap (LO-RANSAC) | opencv"
    )
    refine: bool = Field(True, description="two-view bundle adjustment of the chosen model's pose and points")
    refine_iterations: int = Field(15, ge=1, description="its Levenberg-Marquardt iterations")
    huber_px: float | None = Field(
        None, gt=0.0, description="its Huber kernel [px] (None: the reprojection bound)"
    )


class MonoConfig(_Strict):
    """Monocular tracking: KLT tracks from frame to frame and landmarks triangulated from them."""

    klt_window_px: int = Field(15, ge=5, le=61, description="KLT window side [px]")
    klt_levels: int = Field(3, ge=0, le=8, description="KLT pyramid levels above the image")
    klt_fb_threshold_px: float = Field(
        1.0, gt=0, description="a KLT track is kept when tracking it back lands this close [px]"
    )
    track_spacing_px: float = Field(
        10.0, gt=0, description="new tracks start at features at least this far from a track [px]"
    )
    max_tracks: int = Field(0, ge=0, description="KLT tracks at most (0: as many as the frame has features)")
    init_max_points: int = Field(
        250,
        ge=0,
        description="landmarks of the initial map at most (0: all the initialiser keeps); all of them tie "
        "to the first two keyframes, so the cap bounds what every backend update carries while those "
        "keyframes are in the window",
    )
    min_parallax_deg: float = Field(
        1.0, gt=0, lt=90, description="a track becomes a landmark once its rays differ this much"
    )
    octave_factor: float = Field(
        1.2, ge=1.0, le=2.0, description="projection search radius x factor^octave of the feature"
    )
    max_init_frames: int = Field(
        300,
        ge=2,
        description="frames tracked from one reference before initialisation restarts (the frames in "
        "between are localised once it succeeds, so a long static start costs no frame)",
    )
    descriptor_radius_px: float = Field(
        2.0, gt=0, description="a landmark takes the descriptor of a detected feature this close to its track"
    )
    track_exclusion_px: float = Field(
        3.0, ge=0, description="the projection search skips features this close to a track (its own point)"
    )
    reestimate_fraction: float = Field(
        0.1,
        ge=0,
        description="the pose is re-estimated after the projection search when it adds this share of the "
        "tracked points (fewer barely move a pose from many)",
    )
    init: TwoViewConfig = Field(default_factory=TwoViewConfig, description="two-view initialisation")


# --- tracking: stereo matching (frontend/stereo.py) ----------------------------------------------------


class StereoMatchConfig(_Strict):
    """The descriptor matcher of a rectified pair (defaults: ORB-SLAM2's ComputeStereoMatches except where
    a description says otherwise). The octave scale is the detector's ``orb_scale_factor``."""

    row_tolerance_px: float = Field(
        2.0, gt=0.0, description="|v_left - v_right| at most this x scale^octave of the right keypoint"
    )
    min_disparity_px: float = Field(0.0, ge=0.0, description="accepted disparity range: above this")
    max_disparity_px: float | None = Field(
        None, description="... and up to this (None: fu, i.e. depths down to one baseline)"
    )
    max_descriptor_distance: float = Field(
        75.0,
        gt=0.0,
        description="best Hamming distance allowed ((TH_HIGH + TH_LOW) / 2); x4 for SIFT's L2",
    )
    ratio: float = Field(0.9, gt=0.0, le=1.0, description="best < ratio x second best (1 disables)")
    octave_window: int = Field(1, ge=0, description="right keypoints within this many octaves are candidates")
    sad_half_window: int = Field(5, ge=1, le=15, description="SAD patch half side [px] (5: 11 x 11)")
    sad_search: int = Field(5, ge=2, le=32, description="SAD search +- this [px] at the keypoint's octave")
    patch_normalisation: Literal["mean", "centre"] = Field(
        "mean",
        description="each patch's mean (less biased sub-pixel disparity on textured patches) or its centre "
        "pixel (ORB-SLAM) is subtracted before the SAD",
    )
    subpixel_fit: Literal["parabola", "equiangular"] = Field(
        "parabola", description="sub-pixel fit of the SAD minimum: parabola (ORB-SLAM) | equiangular (V)"
    )
    sad_outlier_factor: float = Field(
        2.1,
        ge=0.0,
        description="matches with SAD >= factor x median SAD are rejected (1.5 x 1.4; 0 disables)",
    )
    mutual: bool = Field(True, description="each right keypoint keeps only its best left keypoint")
    left_right_check_px: float = Field(
        1.0, ge=0.0, description="the right-to-left round trip must land this close [px] (0 disables)"
    )

    @model_validator(mode="after")
    def _check_disparity(self) -> Self:
        if self.max_disparity_px is not None and self.max_disparity_px <= self.min_disparity_px:
            raise ValueError(
                f"max_disparity_px ({self.max_disparity_px}) must be None or > min_disparity_px "
                f"({self.min_disparity_px})"
            )
        return self


class StereoKltConfig(_Strict):
    """Lucas-Kanade from each left keypoint into the right image of a rectified pair: from zero disparity
    the search reaches about window / 2 x 2^levels px."""

    window_px: int = Field(15, ge=5, le=61, description="window side [px], odd")
    levels: int = Field(4, ge=0, le=8, description="pyramid levels above the image")
    fb_threshold_px: float = Field(0.5, gt=0.0, description="tracking back must land this close [px]")
    row_tolerance_px: float = Field(1.0, gt=0.0, description="|v_right - v_left| at most this [px]")
    min_disparity_px: float = Field(0.0, ge=0.0, description="accepted disparity range: above this")
    max_disparity_px: float | None = Field(
        None, description="... and up to this (None: fu, i.e. depths down to one baseline)"
    )

    @model_validator(mode="after")
    def _check(self) -> Self:
        if self.window_px % 2 == 0:
            raise ValueError(f"window_px must be odd, got {self.window_px}")
        if self.max_disparity_px is not None and self.max_disparity_px <= self.min_disparity_px:
            raise ValueError(
                f"max_disparity_px ({self.max_disparity_px}) must be None or > min_disparity_px "
                f"({self.min_disparity_px})"
            )
        return self


class StereoConfig(_Strict):
    """Matching the left keypoints in the right image of a rectified pair."""

    matcher: Literal["klt", "descriptor"] = Field(
        "descriptor",
        description="klt (Lucas-Kanade from each left keypoint along the row, no right detection) | "
        "descriptor (right keypoints, ORB distance, SAD search: ORB-SLAM's ComputeStereoMatches)",
    )
    descriptor: StereoMatchConfig = Field(
        default_factory=StereoMatchConfig, description="the descriptor matcher"
    )
    klt: StereoKltConfig = Field(default_factory=StereoKltConfig, description="the KLT matcher")


# --- tracking: RGB-D (frontend/rgbd.py) ----------------------------------------------------------------


class RgbdConfig(_Strict):
    """Reading a keypoint's depth from the depth image, and the noise that weighs it. The depth range is
    ``tracking.min_depth_m`` / ``max_depth_m``; raw units and invalid values come from camera.yaml."""

    window: int = Field(3, ge=1, le=15, description="side of the square around the keypoint's pixel, odd")
    min_valid: int = Field(5, ge=1, description="valid depth pixels needed in that square")
    max_relative_spread: float = Field(
        0.05,
        ge=0.0,
        description="rejected when (max - min) / median of the square's depths exceeds this: the keypoint "
        "may sit on an occluding edge, where the median is meaningless",
    )
    depth_noise: float = Field(
        0.008,
        gt=0,
        description="depth noise model sigma_z = k z^2 [1/m]: sets the weight of depth in the backend",
    )

    @model_validator(mode="after")
    def _check_window(self) -> Self:
        if self.window % 2 == 0:
            raise ValueError(f"window must be odd, got {self.window}")
        if self.min_valid > self.window**2:
            raise ValueError(f"min_valid ({self.min_valid}) must be at most window^2 ({self.window**2})")
        return self


# --- tracking ---------------------------------------------------------------------------------------


class TrackingConfig(_Strict):
    """Frame-to-local-map tracking and the keyframe policy (frontend/tracker.py), then per sensor."""

    local_keyframes: int = Field(10, ge=1, le=200, description="keyframes whose landmarks form the local map")
    search_radius_px: float = Field(15.0, gt=0, description="projection search radius around the prediction")
    search_radius_wide_px: float = Field(50.0, gt=0, description="radius of the second try when few matches")
    refine_radius_px: float = Field(4.0, gt=0, description="radius of the search after the first PnP")
    max_descriptor_distance: float = Field(80.0, gt=0, description="Hamming (ORB) bound; x4 for SIFT L2")
    ratio: float = Field(0.9, gt=0, le=1, description="best / second-best descriptor distance bound")
    pnp_threshold_px: float = Field(3.0, gt=0, description="RANSAC PnP inlier threshold [px]")
    pnp_confidence: float = Field(0.9999, gt=0, lt=1, description="RANSAC confidence")
    pnp_method: Literal["pycolmap", "opencv"] = Field(
        "pycolmap", description="RANSAC PnP: pycolmap (LO-RANSAC P3P) | opencv (SQPnP RANSAC + LM)"
    )
    refine_iterations: int = Field(
        5,
        ge=1,
        le=100,
        description="Gauss-Newton iterations of a pose refinement from a close start (motion model, search)",
    )
    motion_model_inlier_ratio: float = Field(
        0.8,
        gt=0,
        le=1,
        description="the motion model's pose, refined, is kept when it explains this share of the matches "
        "(else RANSAC PnP; 1 = always RANSAC)",
    )
    min_inliers_ok: int = Field(40, ge=6, description="PnP inliers for state ok")
    min_inliers_weak: int = Field(15, ge=6, description="PnP inliers for state weak (below: lost)")
    max_lost_frames: int = Field(3, ge=1, description="consecutive lost frames before re-initialising")
    inertial_bridge_s: float = Field(
        1.5,
        gt=0,
        description="inertial rigs: frames the images cannot place are predicted by the IMU (state inertial, no "
        "re-initialisation) for up to this long [s] after the last frame they placed",
    )
    kf_tracked_ratio: float = Field(0.75, gt=0, le=1, description="keyframe when inliers < ratio x reference")
    kf_max_interval_s: float = Field(0.5, gt=0, description="keyframe at least this often")
    kf_min_frames: int = Field(1, ge=1, description="frames between keyframes at least")
    max_new_landmarks: int = Field(400, ge=0, description="new landmarks per keyframe at most")
    min_depth_m: float = Field(0.1, gt=0, description="depth range of new landmarks and of RGB-D depth")
    max_depth_m: float = Field(40.0, gt=0, description="depth range of new landmarks and of RGB-D depth")
    cull_min_found_ratio: float = Field(
        0.25, ge=0, le=1, description="landmark culled when found/visible below"
    )
    seed: int = Field(0, description="seed of the RANSAC estimators")
    mono: MonoConfig = Field(default_factory=MonoConfig, description="monocular tracking")
    stereo: StereoConfig = Field(default_factory=StereoConfig, description="stereo matching")
    rgbd: RgbdConfig = Field(default_factory=RgbdConfig, description="RGB-D depth")

    @model_validator(mode="before")
    @classmethod
    def _moved(cls, data: Any) -> Any:
        return _moved_fields(data, _MOVED_TRACKING, "tracking.")

    @model_validator(mode="after")
    def _check_depth_range(self) -> Self:
        if self.max_depth_m <= self.min_depth_m:
            raise ValueError(f"max_depth_m ({self.max_depth_m}) must be > min_depth_m ({self.min_depth_m})")
        return self


def _odd(window: Any) -> Any:
    # the old stereo_klt_window_px was made odd where it was used (w | 1); its successor must be odd
    return window | 1 if isinstance(window, int) else window


# old flat name -> (path of its field under the model, conversion of the value)
_MOVED_TRACKING: dict[str, tuple[tuple[str, ...], Any]] = {
    "stereo_matcher": (("stereo", "matcher"), None),
    "stereo_klt_window_px": (("stereo", "klt", "window_px"), _odd),
    "klt_window_px": (("mono", "klt_window_px"), None),
    "klt_levels": (("mono", "klt_levels"), None),
    "klt_fb_threshold_px": (("mono", "klt_fb_threshold_px"), None),
    "mono_track_spacing_px": (("mono", "track_spacing_px"), None),
    "mono_max_tracks": (("mono", "max_tracks"), None),
    "mono_init_max_points": (("mono", "init_max_points"), None),
    "mono_min_parallax_deg": (("mono", "min_parallax_deg"), None),
    "mono_octave_factor": (("mono", "octave_factor"), None),
    "mono_max_init_frames": (("mono", "max_init_frames"), None),
}
_MOVED_ROOT: dict[str, tuple[tuple[str, ...], Any]] = {
    "rgbd_depth_noise": (("tracking", "rgbd", "depth_noise"), None),
}


def _moved_fields(data: Any, moved: dict[str, tuple[tuple[str, ...], Any]], prefix: str) -> Any:
    """A mapping with the old names of ``moved`` put at their new paths, each with a FutureWarning; a
    value given under both names is an error naming both. Anything else is returned as it came."""
    if not isinstance(data, dict) or not moved.keys() & data.keys():
        return data
    out = dict(data)
    for old, (path, convert) in moved.items():
        if old not in out:
            continue
        value = out.pop(old)
        new = prefix + ".".join(path)
        node = out
        for key in path[:-1]:
            child = node.get(key, {})
            if isinstance(child, BaseModel):
                child = child.model_dump()
            if not isinstance(child, dict):
                raise ValueError(f"{prefix}{old} moved to {new}, but {key} is not a mapping")
            node[key] = child = dict(child)
            node = child
        if path[-1] in node:
            raise ValueError(f"{prefix}{old} and {new} are the same setting: give only {new}")
        node[path[-1]] = value if convert is None else convert(value)
        warnings.warn(
            f"config: {prefix}{old} is now {new}; the old name will go", FutureWarning, stacklevel=2
        )
    return out


# --- backend (backend/smoother.py) ---------------------------------------------------------------------

RobustKernel = Literal["huber", "cauchy", "none"]
LagUnit = Literal["keyframes", "seconds"]
BatchMethod = Literal["lm", "gn", "dogleg"]


class BundleAdjustmentConfig(_Strict):
    """Final global bundle adjustment over all keyframes and landmarks (notes 6.1, 6.2; errata 9, 10)."""

    method: BatchMethod = Field("lm", description="lm (Levenberg-Marquardt) | gn (Gauss-Newton) | dogleg")
    max_iterations: int = Field(100, ge=1, le=10_000, description="optimizer iterations at most")
    relative_error_tol: float = Field(
        1e-6, gt=0.0, lt=1.0, description="stop when the cost decreases by less than this fraction"
    )
    absolute_error_tol: float = Field(
        1e-6, ge=0.0, description="stop when the cost decreases by less than this"
    )


class ImuConfig(_Strict):
    """The IMU between keyframes (backend/factors/imu.py): preintegration noise, first-keyframe priors.
    Densities are continuous-time, in EuRoC sensor.yaml units (defaults: EuRoC's ADIS16448)."""

    gravity: float = Field(9.81, gt=0.0, description="|g| [m/s^2], along -z of the gravity-aligned W")
    accel_noise_density: float = Field(
        2.0e-3, gt=0.0, description="accelerometer white noise [m/s^2/sqrt(Hz)]"
    )
    gyro_noise_density: float = Field(1.6968e-4, gt=0.0, description="gyroscope white noise [rad/s/sqrt(Hz)]")
    accel_random_walk: float = Field(
        3.0e-3, gt=0.0, description="accelerometer bias random walk [m/s^3/sqrt(Hz)]"
    )
    gyro_random_walk: float = Field(
        1.9393e-5, gt=0.0, description="gyroscope bias random walk [rad/s^2/sqrt(Hz)]"
    )
    integration_sigma: float = Field(
        1e-4,
        gt=0.0,
        description="continuous-time sigma of integrating velocity into position (gtsam's integration "
        "covariance = sigma^2 I), which covers the error of the discrete integration",
    )
    prior_velocity_sigma: float = Field(
        1.0, gt=0.0, description="prior on the first keyframe's velocity [m/s] (unknown until the IMU tells)"
    )
    prior_accel_bias_sigma: float = Field(
        0.1, gt=0.0, description="prior on the first keyframe's accelerometer bias, about zero [m/s^2]"
    )
    prior_gyro_bias_sigma: float = Field(
        0.01, gt=0.0, description="prior on the first keyframe's gyroscope bias, about zero [rad/s]"
    )

    # --- the inertial window and its initialisation (backend/inertial.py, backend/inertial_init.py) ------
    relinearize_threshold: float = Field(
        1e-3,
        gt=0.0,
        description="iSAM2 relinearizes a velocity [m/s] or bias whose delta exceeds this (DESIGN.md, "
        "Measured: 0.1 left a velocity wrong, 1e-3 with relinearizeSkip=1 matched LM)",
    )
    init_time_s: float = Field(
        1.0, gt=0.0, description="vision only until the keyframes span this [s]; then the IMU is initialised"
    )
    mono_init_time_s: float = Field(
        2.0,
        gt=0.0,
        description="mono: vision only until the keyframes span this [s] (the scale needs more motion)",
    )
    mono_init_min_keyframes: int = Field(
        5, ge=3, description="mono: ... and number at least this (a mono map's keyframes come ~0.5 s apart)"
    )
    refine_at_s: tuple[float, ...] = Field(
        (5.0, 15.0),
        description="the initialisation is estimated again once the keyframes since the first span each "
        "of these [s] (ORB-SLAM3's refinements); mono rescales the map by it",
    )
    init_min_keyframes: int = Field(
        10, ge=3, description="... and number at least this (ORB-SLAM3's InitializeIMU: 10)"
    )
    gravity_prior_sigma_deg: float = Field(
        1.0,
        gt=0.0,
        description="the window's prior on gravity's tilt [deg], at the initialisation's estimate: no tighter "
        "than this (the estimate's own sigma leaves out the error of the visual poses it holds fixed)",
    )
    init_retry_s: float = Field(
        0.5, gt=0.0, description="a failed initialisation is retried this much later [s]"
    )
    init_span_s: float = Field(
        2.0, gt=0.0, description="the initialisation uses the keyframes of the last init_span_s [s] (at most)"
    )
    init_max_tilt_sigma_deg: float = Field(
        0.1,
        gt=0.0,
        description="an initialisation whose gravity tilt has a larger marginal sigma [deg] fails (too "
        "little rotation to tell accelerometer bias from tilt)",
    )
    init_max_scale_sigma: float = Field(
        0.01,
        gt=0.0,
        description="mono: an initialisation whose log-scale has a larger marginal sigma (the scale's "
        "relative sigma) fails (too little acceleration to measure the scale)",
    )
    init_max_accel_bias: float = Field(
        0.5, gt=0.0, description="an initialisation estimating a larger accelerometer bias [m/s^2] fails"
    )
    init_max_gyro_bias: float = Field(
        0.1, gt=0.0, description="an initialisation estimating a larger gyroscope bias [rad/s] fails"
    )
    anchor_velocity_sigma: float = Field(
        0.05, gt=0.0, description="the window's oldest keyframe: prior on its velocity at its estimate [m/s]"
    )
    anchor_accel_bias_sigma: float = Field(
        0.02, gt=0.0, description="... on its accelerometer bias at its estimate [m/s^2]"
    )
    anchor_gyro_bias_sigma: float = Field(
        1e-3, gt=0.0, description="... on its gyroscope bias at its estimate [rad/s]"
    )
    max_interval_s: float = Field(
        2.0,
        gt=0.0,
        description="keyframes further apart [s] get no IMU factor (the IMU drifts too far); at least "
        "tracking.inertial_bridge_s + kf_max_interval_s, so that the keyframes around a blackout the IMU "
        "bridged keep their factor",
    )


class OdometryConfig(_Strict):
    """Wheel odometry between keyframes (backend/factors/odometry.py): per-sample noise of the readings and
    the planar-motion constraint on what a unicycle does not measure."""

    sigma_v: float = Field(0.02, gt=0.0, description="forward speed noise of one sample [m/s]")
    sigma_omega: float = Field(0.01, gt=0.0, description="yaw rate noise of one sample [rad/s]")
    out_of_plane_sigma_rot: float = Field(
        0.01, gt=0.0, description="roll and pitch change over one keyframe interval [rad] (flat ground)"
    )
    out_of_plane_sigma_trans: float = Field(
        0.01, gt=0.0, description="height change over one keyframe interval [m] (flat ground)"
    )
    max_gap_s: float = Field(
        0.2,
        gt=0.0,
        description="an interval with a longer gap between samples (or to a keyframe) gets no factor",
    )


class GpsConfig(_Strict):
    """GPS fixes on keyframe poses (backend/factors/gps.py)."""

    huber_k: float = Field(
        math.sqrt(7.815),
        gt=0.0,
        description="threshold k of the kernel in sigmas of the whitened 3-dof residual (default sqrt(7.815): "
        "the 95% chi2 bound of 3 dof); a fix further off pulls with a constant (Huber) or decaying (Cauchy) "
        "force",
    )
    kernel: Literal["huber", "cauchy"] = Field("huber", description="robust kernel of the fixes")
    outlier_chi2: float = Field(
        16.27,
        gt=0.0,
        description="a fix with chi2 above this at the estimate is reported rejected (99.9%, 3 dof)",
    )
    max_dt_s: float = Field(
        0.1, gt=0.0, description="a keyframe takes the fix closest in time within this [s]"
    )
    align_min_fixes: int = Field(
        10, ge=3, description="fixes (on keyframes) before the alignment is estimated"
    )
    align_max_rot_sigma_deg: float = Field(
        5.0,
        gt=0.0,
        description="... and until their spread would fix its rotation to this sigma [deg] (Umeyama's "
        "first-order covariance: sigma / sqrt of the spread's moment about each axis)",
    )
    align_prior_sigma_rot: float = Field(
        0.2, gt=0.0, description="weak prior on the alignment: rotation [rad]"
    )
    align_prior_sigma_trans: float = Field(
        2.0, gt=0.0, description="weak prior on the alignment: translation [m]"
    )
    antenna_b: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="the antenna's position in the body frame [m] (lever arm)"
    )


class BackendConfig(_Strict):
    """The online backend: iSAM2 over a sliding window of keyframe poses and the landmarks they see."""

    # --- measurement model -------------------------------------------------------------------------------
    pixel_sigma: float = Field(1.0, gt=0.0, le=100.0, description="pixel noise sigma per axis [px]")
    robust_kernel: RobustKernel = Field("huber", description="huber | cauchy | none, on the whitened error")
    robust_threshold: float = Field(
        math.sqrt(5.991),
        gt=0.0,
        le=100.0,
        description="kernel parameter k in sigmas (default sqrt(5.991): the 95% chi2 bound of 2 dof)",
    )
    min_disparity_px: float = Field(
        0.1, ge=0.0, description="stereo observations with u_left - u_right below this are used as mono"
    )

    # --- window -----------------------------------------------------------------------------------------
    lag_unit: LagUnit = Field("keyframes", description="keyframes | seconds: the unit of `lag`")
    lag: float = Field(
        10.0,
        gt=0.0,
        description="active window: the last `lag` keyframes, or the keyframes of the last `lag` s",
    )
    mono_lag_factor: float = Field(
        1.5,
        ge=1.0,
        le=10.0,
        description="mono keeps this many times `lag` (rounded to whole keyframes): with no depth measured, "
        "a keyframe's scale comes only from the keyframes it shares landmarks with, and the window's "
        "keyframes are re-estimated together before they leave it",
    )
    relinearize_threshold: float = Field(
        0.01, gt=0.0, description="iSAM2 relinearizes a pose whose delta exceeds this (tangent units)"
    )
    relinearize_threshold_landmark: float | None = Field(
        None,
        gt=0.0,
        description="... and a landmark whose delta exceeds this [m]; None: 0.1 for stereo and RGB-D (depth "
        "measured), the poses' threshold for mono",
    )
    relinearize_skip: int = Field(1, ge=1, le=100, description="iSAM2 checks relinearization every n updates")
    iterations_per_keyframe: int = Field(
        2, ge=1, le=20, description="iSAM2 update() calls per keyframe (each is one Gauss-Newton step)"
    )

    # --- gauge and regularisation ----------------------------------------------------------------------
    gauge_sigma_rot: float = Field(1e-4, gt=0.0, description="prior on the first keyframe: rotation [rad]")
    gauge_sigma_trans: float = Field(1e-4, gt=0.0, description="prior on the first keyframe: translation [m]")
    scale_sigma_ratio: float = Field(
        1e-3, gt=0.0, lt=1.0, description="mono: sigma of the first-baseline length prior / that length"
    )
    landmark_prior_depth_ratio: float = Field(
        1.0,
        ge=0.0,
        description="weak prior on a landmark's initial guess, sigma = ratio x its depth (0 = none)",
    )
    keyframe_prior_min_observations: int = Field(
        10, ge=0, description="a keyframe with fewer observation factors gets a weak prior at its guess"
    )
    keyframe_prior_sigma_rot: float = Field(0.3, gt=0.0, description="that weak prior: rotation [rad]")
    keyframe_prior_sigma_trans: float = Field(1.0, gt=0.0, description="that weak prior: translation [m]")

    # --- landmark admission and removal ------------------------------------------------------------------
    min_parallax_deg: float = Field(
        1.0, ge=0.0, lt=90.0, description="mono: a landmark enters once two of its rays differ this much"
    )
    min_depth: float = Field(1e-3, gt=0.0, description="a landmark must lie this far in front of its cameras")
    outlier_chi2_mono: float = Field(5.991, gt=0.0, description="chi2 bound of a 2-dof (u, v) residual")
    outlier_chi2_stereo: float = Field(
        7.815, gt=0.0, description="chi2 bound of a 3-dof (uL, uR, v) residual"
    )
    outlier_patience: int = Field(
        2, ge=1, le=100, description="updates in a row over the bound before a landmark is removed"
    )

    bundle_adjustment: BundleAdjustmentConfig = Field(
        default_factory=BundleAdjustmentConfig, description="final global bundle adjustment"
    )
    imu: ImuConfig = Field(
        default_factory=ImuConfig, description="IMU factors (used only by an inertial rig)"
    )
    odometry: OdometryConfig = Field(
        default_factory=OdometryConfig, description="wheel-odometry factors (used only with odometry)"
    )
    gps: GpsConfig = Field(default_factory=GpsConfig, description="GPS factors (used only with GPS)")

    @model_validator(mode="after")
    def _check_lag(self) -> Self:
        if self.lag_unit == "keyframes" and (self.lag != int(self.lag) or self.lag < 2):
            raise ValueError(f"lag in keyframes must be an integer >= 2, got {self.lag}")
        return self


# --- the pipeline: the root of the tree ------------------------------------------------------------


class LoopConfig(_Strict):
    """Loop closure (pipeline/loop_closing.py; notes 7.4): place recognition by bag of words, geometric
    verification, and the pose-graph correction of the map. Stereo and RGB-D (with or without the IMU), without
    odometry or GPS."""

    enabled: bool = Field(True, description="detect and close loops (stereo and RGB-D, also with the IMU)")
    vocabulary: str | None = Field(
        None, description="vocabulary file (slam-service vocabulary build); default: the shipped ORB one"
    )
    candidates: int = Field(3, ge=1, le=20, description="best-scoring keyframes verified per keyframe")
    region_keyframes: int = Field(
        5,
        ge=0,
        le=50,
        description="a candidate's covisible keyframes whose landmarks are matched with its own",
    )
    min_matches: int = Field(20, ge=6, description="descriptor matches with a candidate's region at least")
    min_inliers: int = Field(15, ge=6, description="RANSAC PnP inliers at least")
    min_refined: int = Field(50, ge=6, description="inliers after the search by projection at least")
    confirmations: int = Field(
        3, ge=1, le=10, description="consecutive keyframes that must find the same region (ORB-SLAM3: 3)"
    )
    max_disagreement_m: float = Field(
        0.05, gt=0, description="confirmations agree on the correction's translation within this [m]"
    )
    max_disagreement_deg: float = Field(
        2.0, gt=0, description="confirmations agree on the correction's rotation within this [deg]"
    )
    min_covisible: int = Field(
        100, ge=1, description="shared landmarks of a covisibility edge of the pose graph (ORB-SLAM: 100)"
    )
    cooldown_keyframes: int = Field(10, ge=0, description="keyframes after a correction before the next loop")
    relocalise_s: float = Field(
        2.0,
        ge=0,
        description="a lost camera is relocalised in the map for this long (frames with features) before a "
        "new map is started at the motion model's pose",
    )


class PipelineConfig(_Strict):
    """The resolved configuration of a run (written to DIR/config.yaml)."""

    features: DetectorConfig = Field(default_factory=DetectorConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)

    @model_validator(mode="before")
    @classmethod
    def _moved(cls, data: Any) -> Any:
        return _moved_fields(data, _MOVED_ROOT, "")

    def with_imu_noise(self, noise: dict[str, float]) -> PipelineConfig:
        """This configuration with a sensor's IMU noise (``imu0/sensor.yaml``, a session's ``setup.imu``)
        in the ``backend.imu`` fields the user left at their defaults: what the user set wins."""
        imu = self.backend.imu
        update = {k: v for k, v in noise.items() if k not in imu.model_fields_set}
        backend = self.backend.model_copy(update={"imu": imu.model_copy(update=update)})
        return self.model_copy(update={"backend": backend})
