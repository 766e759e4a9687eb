"""The detect stage's settings (``fvla-track detect --config F --set name=value``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DetectConfig:
    # -- the detector ---------------------------------------------------------------------------
    min_decision_margin: float = 20.0  # pupil-apriltags' decision margin; below: rejected
    max_hamming: int = 1  # bit errors corrected; 36h11 allows 2, which admits more false ids
    decode_sharpening: float = 0.25
    min_white_black_diff: int = 15  # grey levels of local contrast a pixel needs to be part of a
    # quad: the library's 5 lets sensor noise in flat regions make most of the detector's work
    detector_threads: int = 1  # per view; views are small, and the decoder holds the other core
    view_quad_decimate: float = 1.5  # pupil's quad_decimate in the magnified tracking views (1: none):
    # quads found a third faster. Decimation loses some tags outright (steeply tilted, small), so a
    # view whose decimated pass misses a tag its gripper showed in the last frame, or finds none of
    # its tags well enough, is searched again undecimated. The search crops are never decimated.

    # -- the tracking view: one magnified view around each gripper's predicted pose -------------
    target_tag_px: float = 24.0  # magnify until the smallest facing tag spans about this (3 px a module
    # of tag36h11: pupil decodes there, and the corners come from the fit, at fit_module_px)
    max_zoom: float = 3.0  # never more than this times the fisheye's own resolution
    track_margin: float = 1.25  # the view's half-angle: the body's spread times this ...
    track_pad_deg: float = 1.5  # ... plus this, for the prediction's error ...
    unseen_pad_deg_per_s: float = 30.0  # ... plus, for a gripper unseen for over unseen_grace_s, this
    # per second unseen (a hand's angular speed at working distances), up to unseen_pad_max_deg
    unseen_grace_s: float = 0.05
    unseen_pad_max_deg: float = 20.0
    track_max_px: int = 480  # larger views are rendered at a lower zoom
    track_min_px: int = 96
    max_prediction_s: float = 0.25  # extrapolate a pose at most this far past its last
    # measurement; a prediction this recent settles a single tag's planar flip
    lost_turn_deg_per_s: float = 45.0  # an older pose (up to reacquire_s) settles one only where
    # one flip lies within what the gripper can have turned since, at this rate, the other beyond twice that
    reacquire_s: float = 1.0  # a lost gripper is looked for around its last pose this long

    # -- the search: crops tiling the fisheye's image circle ------------------------------------
    search_tile_px: int = 512
    search_overlap_px: int = 80  # any tag smaller than this lies whole inside some tile
    search_tiles_per_frame: int = 4  # while a gripper is lost, this many crops per frame (the
    # first frame of an episode is searched whole) ...
    idle_search_tiles_per_frame: int = 1  # ... and this many once it has been gone idle_after_s
    idle_after_s: float = 2.0  # (or was never seen): an absent gripper costs little

    # -- the pose --------------------------------------------------------------------------------
    inlier_px: float = 3.0  # a tag fits a candidate pose if its corners' RMS error is below this
    max_tag_reproj_px: float = 2.5  # after the fit, a tag worse than this (and than
    reject_ratio: float = 4.0  # this times the others' median) is inconsistent with the body
    ambiguity_ratio: float = 3.0  # a flip whose error is within this factor (plus
    ambiguity_px: float = 0.5  # this, the corners' noise) of the best is ambiguous: the
    # previous pose decides, and without a recent one the frame gets no pose
    huber_px: float = 1.0  # robust loss on corner residuals in the refinement
    blur_ref_px: float = 5.0  # a corner predicted to move m px a frame has its error along that
    # motion weighted by 1 / sqrt(1 + (m / this)²): blur shrinks quads along it (0: off)
    refine_iterations: int = 8

    # -- the corners: fitted to the tag's printed pattern (tag_fit.py) ---------------------------
    fit_corners: bool = True  # fit each tag's corners to its pattern (blur, surround and tilt included) ...
    fit_min_motion_modules: float = 0.0  # ... where it moves at least this many of its modules a frame
    # (pupil's quads are off when still too; raise it to trade accuracy for speed)
    fit_exposure_guess: float = 0.5  # the exposure's share of the frame period, until the fits measure it
    fit_module_px: float = 2.5  # fit where a module spans about this many pixels (a magnified view is reduced)
    fit_sigma_px: float = 0.6  # the image's own blur at that scale, a Gaussian's sigma
    fit_blur_step_px: float = 1.0  # the exposure's motion is averaged over instants this far apart ...
    fit_blur_max_samples: int = 9  # ... at most this many
    fit_iterations: int = 8  # at most; a fit ends where its next step would move no corner a fiftieth of a pixel
    fit_max_shift: float = 0.08  # a fitted corner moves at most this share of the tag's side
    fit_border_margin: float = 0.25  # modules kept clear of the white border's outer edge
    fit_outlier_scale: float = 1.0  # pixels off the model by more than this many times the residuals'
    # robust spread count less and less (Cauchy's loss): a finger over part of a tag is not fitted

    # -- the scene behind the grippers (background.png, for the state stage: tracking/background.py) --
    background_frames: int = 24  # frames sampled, spread over the episode, where every gripper was measured (0: none)
    background_min_frames: int = 5  # fewer samples than this: no background.png
    background_pad_m: float = 0.02  # the grippers' boxes left out of each sample are grown by this: the
    # pose's error, and the open fingers' thickness beyond the jaw's inner faces (open_width_m)
    background_agreement: float = 0.75  # a pixel is known where at least this share of the samples that
    background_tolerance: float = 0.04  # show it free lie within this of their median (grey, in [0, 1];
    # StateConfig.scene_tolerance's): elsewhere the scene changed during the episode (on a synthetic
    # episode 6 pixels in 10,000 fall under 0.75)

    def __post_init__(self) -> None:
        if self.min_decision_margin < 0 or self.max_hamming not in (0, 1, 2):
            raise ValueError("min_decision_margin must be >= 0 and max_hamming 0, 1 or 2")
        if not 0 <= self.min_white_black_diff <= 255:
            raise ValueError("min_white_black_diff must lie in 0..255 grey levels")
        if not (self.target_tag_px > 0 and self.max_zoom >= 1.0 and self.track_margin >= 1.0):
            raise ValueError("target_tag_px must be positive, max_zoom and track_margin >= 1")
        if not 0 < self.track_min_px <= self.track_max_px:
            raise ValueError("need 0 < track_min_px <= track_max_px")
        if not 0 <= self.search_overlap_px < self.search_tile_px:
            raise ValueError("need 0 <= search_overlap_px < search_tile_px")
        if min(self.search_tiles_per_frame, self.idle_search_tiles_per_frame) < 1 or self.idle_after_s < 0:
            raise ValueError("search_tiles_per_frame and idle_search_tiles_per_frame must be >= 1, "
                             "idle_after_s >= 0")
        if min(self.inlier_px, self.max_tag_reproj_px, self.huber_px, self.reject_ratio) <= 0 or \
                min(self.ambiguity_px, self.blur_ref_px) < 0:
            raise ValueError("the pose thresholds must be positive")
        if min(self.unseen_pad_deg_per_s, self.unseen_grace_s, self.unseen_pad_max_deg) < 0:
            raise ValueError("unseen_pad_deg_per_s, unseen_grace_s and unseen_pad_max_deg must be >= 0")
        if self.detector_threads < 1 or self.refine_iterations < 1:
            raise ValueError("detector_threads and refine_iterations must be >= 1")
        if self.background_frames < 0 or self.background_min_frames < 1 or self.background_pad_m < 0 \
                or not 0 <= self.background_agreement <= 1 or not 0 <= self.background_tolerance < 1:
            raise ValueError("background_frames must be >= 0, background_min_frames >= 1, background_pad_m >= 0, "
                             "background_agreement in [0, 1] and background_tolerance in [0, 1)")
        decimate = self.view_quad_decimate
        if not (decimate == 1.5 or (decimate >= 1 and float(decimate).is_integer())):
            raise ValueError("view_quad_decimate must be 1 (no decimation), 1.5 or a whole number: "
                             "pupil-apriltags decimates by no other factor")
        if min(self.fit_module_px - 1, self.fit_sigma_px, self.fit_blur_step_px, self.fit_max_shift,
               self.fit_outlier_scale) <= 0 or min(self.fit_blur_max_samples, self.fit_iterations) < 1 \
                or min(self.fit_min_motion_modules, self.fit_border_margin) < 0 \
                or not 0 < self.fit_exposure_guess <= 1:
            raise ValueError("the corner fit's settings: fit_module_px must exceed 1, fit_sigma_px, "
                             "fit_blur_step_px, fit_max_shift and fit_outlier_scale be positive, fit_blur_max_samples "
                             "and fit_iterations >= 1, fit_min_motion_modules and fit_border_margin >= 0, "
                             "fit_exposure_guess in (0, 1]")


@dataclass(frozen=True)
class StateConfig:
    """The open/closed classifier: its views, its training (``fvla-calibrate state``) and the
    temporal decoding (``fvla-track state``). A state model keeps the view settings it was
    trained with; the decoding settings apply when it is used."""

    # -- the jaw view (stored in the model) -------------------------------------------------------
    view_px: int = 48  # the classifier's input, square
    view_supersample: int = 2  # rendered this much larger, then area-averaged
    view_margin: float = 1.4  # the view spans the jaw region's larger side times this
    view_mask: bool = True  # blank the pixels that cannot show the fingers (behind the body, or off the jaw)
    view_mask_region_m: float = 0.02  # the fingers' sweep: this far beyond their inner faces, and deep
    view_priors: bool = True  # two more input channels: where closed and open fingers would show ...
    view_finger_thickness_m: float = 0.015  # ... were they this thick and deep
    jaw_min_sight: float = 0.2  # a view is rendered (for training and classifying) only where this
    # share of the fingers' sample points is in sight, closed or open (not behind the body or an
    # occluder: tracking/sight.py); 0: always. Low, because a view shows more than the ten points
    # down the fingers' middles: with the rail declared, 0.5 hid the default jaw's closed stretches whole

    # -- training ----------------------------------------------------------------------------------
    augment_copies: int = 6  # views per labelled frame, each at a pose jittered by ...
    augment_pos_mm: float = 2.0  # ... at least this (the frame's own sigma from the smoother if larger)
    augment_rot_deg: float = 1.5  # ... and this
    augment_gain: float = 0.3  # brightness and contrast jitter, relative
    augment_noise: float = 0.03  # added pixel noise, in [0, 1] grey units
    epochs: int = 15
    batch_size: int = 64
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    holdout_block_frames: int = 30  # every holdout_every-th block of this many frames is held out
    holdout_every: int = 5  # to measure the model on frames it did not see (0: train on all)
    min_frames_per_state: int = 10  # labelled, tracked frames each state needs in the clip
    seed: int = 0
    ensemble: int = 3  # networks trained (from seeds seed, seed + 1, ...) and their logits averaged: outside
    # the clip's views one network's errors depend on its seed (on a bench session 9, 57 and 9 frame errors)

    # -- temporal decoding (a two-state HMM) -----------------------------------------------------
    switch_per_s: float = 0.2  # the prior rate of open/closed changes while the hand moves ...
    still_switch_boost: float = 9.0  # ... and 1 + this times it while the hand is still (the jaw
    # works while the hand pauses: where the jaw cannot be seen, a change is placed there)
    still_speed_mps: float = 0.05  # the TCP speed below which the hand counts as still
    speed_window_s: float = 0.5  # the speed is the displacement over this long: about the jaw's travel, so that
    # a pause to work the jaw reads as still and the instant a reach slows to zero between two moves does not
    p_floor: float = 0.02  # a frame's probability is clipped to [p_floor, 1 - p_floor]: no
    # single frame is certain enough to outweigh its neighbours
    batch_frames: int = 256  # views classified together
    clip_views_deg: float = 10.0  # a classified frame seen from farther than this from every labelled
    # clip frame of a state is counted as outside the clip's views (tracking/coverage.py), and ...
    outside_evidence: float = 0.5  # ... its P(open) counts with its log-odds times this (1: as any other
    # frame's): the network's confidence there was never checked against a label, so a run of
    # mid-confidence frames (something dark behind the open place) must not outweigh the switch prior

    # -- the open place against the scene behind the grippers (the detect stage's background.png) --
    scene_tolerance: float = 0.04  # a pixel within this of the scene (grey, in [0, 1]) shows the scene
    scene_min_px: int = 20  # the open fingers' place needs this many view pixels with nothing of the
    # gripper behind them (tracking/sight.py's clear_of_gripper) to be judged
    scene_open_quantile: float = 0.99  # a frame whose open place shows the scene on a larger share than
    scene_margin: float = 0.05  # this quantile of the clip's open frames' shares, plus this, ...
    scene_min_share: float = 0.4  # ... and at least this (the fingers' places are boxes: around real
    # fingers, seen from sides the clip did not show, part of them shows the scene) is not open:
    scene_p_open: float = 0.05  # its P(open) is held to at most this (1: the test off) ...
    scene_closed_quantile: float = 0.01  # ... and a frame whose share is under this quantile of the clip's
    # closed frames' shares, less scene_margin (and under the threshold above), has something in the open
    # fingers' place, seen from a side the clip did not show: its P(open) is held to at least 1 - scene_p_open
    # (0: the test off) ...
    scene_occupied_min_s: float = 0.5  # ... where such frames last this long: a hand passing in front of a
    # closed jaw is gone sooner than the jaw could open and close again
    change_window_s: float = 0.25  # with the test, a decoded change moves at most this far (into open, up to
    # twice this back), to where the open place's share levels off as the fingers stop on what they
    # hold or leaves the level as they let go (tracking/state_timing.py) ...
    change_level_tolerance: float = 0.05  # ... within this of the closed stretch's share (0 s: off)

    # -- finger tags (gripper.json's finger_tags): the opening measured, used where they are seen --
    finger_open_fraction: float = 0.75  # the first decoding counts the jaw open above this share of
    # its travel (closed_width_m to open_width_m): above the widest object it holds, which keeps it that far open
    finger_closed_fraction: float = 0.5  # the second: closed below this share of the travel (the
    # half-way mark a command crosses), or resting on what it holds, ...
    finger_hold_margin_sigma: float = 3.0  # ... up to this many standard errors above its held width
    finger_max_rms_px: float = 1.5  # a finger tag's corners must fit the measured width this well
    finger_noise_px: float = 0.5  # the least corner noise assumed for the width's standard error
    finger_sigma_floor_m: float = 0.001  # ... and the least standard error (the body pose's own error)
    finger_slack_m: float = 0.01  # a width this far outside the jaw's travel is a wrong detection

    def __post_init__(self) -> None:
        if self.view_px < 8 or self.view_supersample < 1 or self.view_margin <= 0:
            raise ValueError("need view_px >= 8, view_supersample >= 1 and view_margin > 0")
        if not 0 <= self.jaw_min_sight <= 1:
            raise ValueError("jaw_min_sight must lie in [0, 1]")
        if self.augment_copies < 1 or min(self.augment_pos_mm, self.augment_rot_deg, self.augment_gain,
                                          self.augment_noise) < 0:
            raise ValueError("augment_copies must be >= 1 and the augmentation sizes >= 0")
        if min(self.epochs, self.batch_size, self.min_frames_per_state, self.batch_frames, self.ensemble) < 1 \
                or self.learning_rate <= 0:
            raise ValueError("epochs, batch_size, min_frames_per_state, batch_frames, ensemble and learning_rate must "
                             "be positive")
        if self.holdout_block_frames < 1 or self.holdout_every < 0 or self.holdout_every == 1:
            raise ValueError("holdout_block_frames must be >= 1 and holdout_every 0 or >= 2")
        if not 0 < self.clip_views_deg <= 180:
            raise ValueError("clip_views_deg must lie in (0, 180]")
        if not 0 < self.outside_evidence <= 1:
            raise ValueError("outside_evidence must lie in (0, 1]")
        if not 0 <= self.scene_tolerance < 1 or self.scene_min_px < 1 or not 0 < self.scene_open_quantile <= 1 \
                or self.scene_margin < 0 or not 0 <= self.scene_min_share < 1 or not 0 < self.scene_p_open <= 1 \
                or not 0 <= self.scene_closed_quantile < 1 or self.scene_occupied_min_s < 0:
            raise ValueError("need scene_tolerance in [0, 1), scene_min_px >= 1, scene_open_quantile in (0, 1], "
                             "scene_margin >= 0, scene_min_share in [0, 1), scene_p_open in (0, 1] and "
                             "scene_closed_quantile in [0, 1), scene_occupied_min_s >= 0")
        if self.change_window_s < 0 or self.change_level_tolerance < 0:
            raise ValueError("change_window_s and change_level_tolerance must be >= 0")
        if not self.switch_per_s > 0 or not 0 < self.p_floor < 0.5:
            raise ValueError("switch_per_s must be positive and p_floor in (0, 0.5)")
        if self.still_switch_boost < 0 or not self.still_speed_mps > 0 or not self.speed_window_s > 0:
            raise ValueError("still_switch_boost must be >= 0, still_speed_mps and speed_window_s positive")
        if not 0 < self.finger_closed_fraction <= self.finger_open_fraction < 1 or self.finger_hold_margin_sigma < 0:
            raise ValueError("need 0 < finger_closed_fraction <= finger_open_fraction < 1 and "
                             "finger_hold_margin_sigma >= 0")
        if not 0 < self.finger_open_fraction < 1 or min(self.finger_max_rms_px, self.finger_noise_px,
                                                         self.finger_sigma_floor_m) <= 0 or self.finger_slack_m < 0:
            raise ValueError("finger_open_fraction must lie in (0, 1), the finger tolerances be positive and "
                             "finger_slack_m >= 0")
