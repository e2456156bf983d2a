# Labeler parameters of the KITTI raw recordings (and KITTI-360's, the same car and lidar),
# applied automatically by the kitti-raw and kitti-360 readers; a user's --params file
# overrides any key.  Names are LabelerConfig's (the authors' names where they exist).
#
# Vehicle: VW Passat B6 Variant (wheelbase 2.71 m, track 1.55 m).  Velodyne HDL-64E on the
# roof, 1.73 m above the ground (KITTI's setup figure).  Wheel-contact points in the lidar
# frame (x forward, y left, z up): the front wheels, the seed paper's authors' values for
# KITTI-360's car.
center_scan_loc: [1.9, 0.0, -1.73]
l_wheel_scan_loc: [1.9, 0.8, -1.73]
r_wheel_scan_loc: [1.9, -0.8, -1.73]
track_width: 1.6                 # m: wheel targets at +/-0.8 m, the origin wheels' spacing
# Twice the half track (the ratio of the authors' 2 m to their 1 m); the default 2 m lets the
# lowest beams' hood returns pass as wheel points.
max_center2wheel_distance: 1.6
# The HDL-64E samples a ring every ~0.09 deg, 2x the authors' VLP-32C, so millimetre range
# noise sums into G twice as fast; 0.05 still puts a 10 cm kerb at l_g < 0.02.
gradient_label_std: 0.05
# occlusion_range_margin stays off (the method's ring order): on the real drive the 0.1 m
# margin (set for the object-benchmark frame with a car close ahead) drops every ring of
# frame 0 as occluded (tests/test_kitti_raw.py).
# A real drive ends: frames with less future path than this are skipped (the reason is in
# the manifest); above it they are labelled with the path there is.
min_trajectory_length: 30.0
# HDL-64E: multipath ghosts mirrored below the road (drop points > 3 m below the lidar) and
# a specified range of 120 m (farther returns dropped).
scan_min_z: -3.0
scan_max_range: 120.0
# Karlsruhe's streets are wider than the trajectory's 3 widths of camera side negatives: the
# parking lane beyond the oncoming lane lies 5-8 m left of the trajectory, and in the houses'
# shade while the driven lane is in the sun.  There the side negatives taught the camera the
# lane as background and the mean with the lidar kept about half of it; sparing the patches
# the lidar label (with the gradient cue) calls road at 0.8 or more makes it road
# (tests/test_kitti_raw.py; docs/camera-tuning.md "Side negatives where the lidar says road").
camera_side_negatives_lidar_below: 0.8
# The camera backbone: EfficientNet-Lite1 (1.1x Lite0's depth, ImageNet weights in the label
# extra).  On the drive's hand-drawn outlines C+H+G+CRF 87.7 -> 90.4 kerb to kerb (5 of 6
# frames up) and 89.8 -> 90.7 lanes only; on the synthetic winter families it trades level
# shoulders for the rest, so Lite0 stays the default (docs/camera-tuning.md "A deeper backbone").
features: efficientnet-lite1
# The camera taught by the trajectory alone (the C row, no lidar teacher) takes its side
# negatives beyond 8 trajectory widths, not 3: at the 1.6 m track 3 widths end 4.8 m beside the
# path, on the oncoming lane and the parking lane (5-8 m left, above); 8 widths (12.8 m) lie
# beyond the far kerb.  On the drive's hand-drawn outlines C 58.0 -> 75.3 kerb to kerb
# (frames 0, 6, 12, 19: 57.5 -> 75.4; the check frames 3, 15: 59.1 -> 75.1); no other row moves
# (docs/camera-tuning.md "The camera alone on a city street").
camera_side_negatives_alone: 8.0
