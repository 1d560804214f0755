# Head-camera calibration for clp-klipper (read by `clp detect`, `clp render`, the controller;
# written by `clp calibrate`). Modelled on the paper's setup: a 3840x2160 camera rigidly
# mounted on the print head, looking straight down from ~56 mm above the layer, giving
# 35.8 px/mm on a layer 1 mm below the nozzle tip (the default capture lift); 0.4 mm nozzle.
# This file is CameraModel.example().to_dict() (clp_klipper/vision/camera.py).
#
# Small errors of this model (a mount that slipped a little, backlash, a scale 1-3 % off) are
# taken out per layer by the outline registration (docs/vision.md, "Outline registration"):
# each layer's report records the correction, and a drift across layers says the mount moved.
# Beyond +-1.5 mm / 3 degrees the layer is not judged: recalibrate (`clp calibrate`).
# A photo without a calibration: `clp detect IMG --px-per-mm S --region frame` (no file needed).
#
# The four keys below are an interface other tools read and write: keep their names.
# Other keys are allowed and kept when a tool rewrites the file.

# Frame size the intrinsics belong to: [width, height] in px. A frame of another size is
# refused ("cannot judge: wrong frame size"): calibrate at the resolution you capture at.
image_size: [3840, 2160]

# Intrinsics (px): [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]. fx = fy = 35.8 px/mm x 56 mm.
camera_matrix:
- [2004.8, 0.0, 1920.0]
- [0.0, 2004.8, 1080.0]
- [0.0, 0.0, 1.0]

# Lens distortion, OpenCV order [k1, k2, p1, p2, k3] (4, 5, 8, 12 or 14 values). The
# contours are projected with it (cv2.projectPoints), so frames are never undistorted.
dist_coeffs: [0.0, 0.0, 0.0, 0.0, 0.0]

# T_CN, 4x4, mm: maps a point in the nozzle frame (bed axes, origin at the nozzle tip) into
# the camera frame (OpenCV: x right, y down, z forward). Here: camera 40 mm in -Y from the
# nozzle and 55 mm above its tip, looking straight down (x_c = x, y_c = -y, z_c = -z).
# With the nozzle at G-code position n at capture, T_CB = T_CN . T_NB with T_NB a
# translation by -n.
T_camera_nozzle:
- [1.0, 0.0, 0.0, 0.0]
- [0.0, -1.0, 0.0, -40.0]
- [0.0, 0.0, -1.0, 55.0]
- [0.0, 0.0, 0.0, 1.0]
