"""Relative pose of two cameras from their ORB features: pure functions of arrays.

Modules: `estimate` (`estimate_pose`, "auto", the quality bounds), one module per method (`rigid3d`, `pnp`,
`essential`, `paper`) over the shared machinery of `base` (configuration, result type, matching, residual
models, refinement), `covariance` (the calibrated pose covariance and the noise models behind it), `metrics`
(errors against ground truth), and for the tools `datasets`
(image pairs with ground truth from files), `feature_kinds` (other features than the wire's ORB, e.g. SIFT,
for the evaluation), `ground_truth` (a timed ground-truth trajectory and the uncertainty its timestamps
leave), `simulated` (pairs of known noise), `calibration` (errors over the reported sigmas) and
`evaluation` (every method on every pair, scored).

Convention: the pose (R, t) maps points of camera A to camera B, X_B = R X_A + t, which is what
`cv2.recoverPose(E, pts_A, pts_B)` estimates. Camera frames are OpenCV's (x right, y down, z forward),
metres. The ego, as camera A, brings the other camera's points into its own frame as X_A = R^T (X_B - t).

Methods (`ego.pose.estimate.estimate_pose(a, b, method=...)`):

* "paper": the paper's pipeline as published: brute-force Hamming kNN, ratio 0.7, essential matrix with
  OpenCV's RANSAC (1 px), recoverPose with the cheirality check, scale = median of depth / triangulated
  depth. It only refuses when it cannot produce an answer: it has no reliability check of its own.
* "essential": the same idea made robust: one-to-one matches, MAGSAC++ (USAC) essential matrix,
  Levenberg-Marquardt refinement of the Sampson error of the inliers, and metric scale (when depth is
  known on either side) from the reprojection of the depth points along the recovered direction, which is
  not biased the way depth / triangulated depth is at short baselines.
  The final fit uses a 2.5-sigma gate (the RANSAC's 1.5 sigma would waste half the information), and a
  second minimum the matches cannot tell apart (near-planar scenes) is refused as degenerate.
* "pnp": depth on one side: 3-D points from that camera's depth against the other camera's keypoints,
  RANSAC P3P, then refinement of the reprojection error on the inliers, whitened by its covariance under
  the keypoint and depth noise.
* "rigid3d": depth on both sides: RANSAC over 3-point rigid alignments (Kabsch), then inliers by and
  refinement of the 3-D residual R X_A + t - X_B whitened by its covariance (which weighs each depth by
  how well it is observed, unlike a plain 3-D least-squares fit).
* "auto" (the default) picks by the data, never by trying several and keeping the best (which would turn
  refusals into chance acceptances): rigid3d if enough matches have depth on both sides, else pnp if
  enough have depth on one side, else essential.

Every result carries its quality (matches, inliers, residual, calibrated covariance of rotation and
translation) and a status: "ok", or "refused" with a reason key when the pair cannot give a reliable pose.
Keypoint noise is modelled as `pixel_sigma * scale_factor ** octave` (ORB pyramid level); inlier gates,
weights and the refusal thresholds are all expressed in that unit, not tuned to any data set.

Euler angles: `rpy_deg` follows the project's convention (`shared.geometry`, and the `rpy_deg` of a
configured pose): roll, pitch, yaw in degrees of R itself with R = Rz(yaw) Ry(pitch) Rx(roll) about the
OpenCV camera axes, so `coop pose` output can be pasted into a configuration unchanged. Note that in
camera axes a level camera's pan is about y (the pitch slot). `body_rpy_deg` gives the vehicle reading:
camera B's orientation relative to A in A's body frame (x forward, y left, z up), positive yaw = B turned
left of A, which is how the paper's IMU-based figures (yaw 19 deg) read.
"""
