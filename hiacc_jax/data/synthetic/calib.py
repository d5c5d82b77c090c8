# ruff: noqa: E501  (a verbatim calibration file)
"""The real KITTI raw-data camera calibration the synthetic world's ground camera uses.

A verbatim copy of a KITTI ``calib_cam_to_cam.txt`` (a 1224x370 rectified day; source:
``shared/kitti_format/calib_cam_to_cam.txt``), embedded as text so the package needs no data files.
The synthetic dataset writes it unchanged as ``raw_data/<day>/calib_cam_to_cam.txt``, or, for
resized ground images, with the left colour camera's lines rewritten (`calibration_text`).
"""

import numpy as np

from hiacc_jax.data.kitti_layout import calib_p_rect_02, calib_s_rect_02, parse_calib_text

KITTI_CALIB_CAM_TO_CAM_TXT = """calib_time: 09-Jan-2012 13:58:50
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.812178e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.758994e+02 2.471364e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.791375e-01 2.148119e-01 1.227094e-03 2.343833e-03 -7.910379e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: -7.686159e-17 -2.989062e-17 -1.366428e-16
S_rect_00: 1.224000e+03 3.700000e+02
R_rect_00: 9.999128e-01 1.009263e-02 -8.511932e-03 -1.012729e-02 9.999406e-01 -4.037671e-03 8.470675e-03 4.123522e-03 9.999556e-01
P_rect_00: 7.070493e+02 0.000000e+00 6.040814e+02 0.000000e+00 0.000000e+00 7.070493e+02 1.805066e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_01: 1.392000e+03 5.120000e+02
K_01: 9.863925e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.821423e+02 2.588854e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_01: -3.673556e-01 1.862563e-01 8.496128e-05 1.699076e-04 -5.822524e-02
R_01: 9.993552e-01 1.830187e-02 -3.089048e-02 -1.855578e-02 9.997962e-01 -7.952999e-03 3.073863e-02 8.521068e-03 9.994911e-01
T_01: -5.370000e-01 4.509875e-03 -1.198621e-02
S_rect_01: 1.224000e+03 3.700000e+02
R_rect_01: 9.997157e-01 -8.395891e-03 2.231435e-02 8.304757e-03 9.999568e-01 4.173646e-03 -2.234842e-02 -3.987145e-03 9.997423e-01
P_rect_01: 7.070493e+02 0.000000e+00 6.040814e+02 -3.797842e+02 0.000000e+00 7.070493e+02 1.805066e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_02: 1.392000e+03 5.120000e+02
K_02: 9.569475e+02 0.000000e+00 6.939767e+02 0.000000e+00 9.522352e+02 2.386081e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_02: -3.750956e-01 2.076838e-01 4.348525e-04 1.603162e-03 -7.469243e-02
R_02: 9.999838e-01 -5.012736e-03 -2.710741e-03 5.002007e-03 9.999797e-01 -3.950381e-03 2.730489e-03 3.936758e-03 9.999885e-01
T_02: 5.989688e-02 -1.367835e-03 4.637624e-03
S_rect_02: 1.224000e+03 3.700000e+02
R_rect_02: 9.998691e-01 1.512763e-02 -5.741851e-03 -1.512861e-02 9.998855e-01 -1.287536e-04 5.739247e-03 2.156030e-04 9.999835e-01
P_rect_02: 7.070493e+02 0.000000e+00 6.040814e+02 4.575831e+01 0.000000e+00 7.070493e+02 1.805066e+02 -3.454157e-01 0.000000e+00 0.000000e+00 1.000000e+00 4.981016e-03
S_03: 1.392000e+03 5.120000e+02
K_03: 9.011007e+02 0.000000e+00 6.982947e+02 0.000000e+00 8.970639e+02 2.377447e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_03: -3.686011e-01 1.908666e-01 -5.689518e-04 3.332341e-04 -6.302873e-02
R_03: 9.995054e-01 1.665288e-02 -2.667675e-02 -1.671777e-02 9.998578e-01 -2.211228e-03 2.663614e-02 2.656110e-03 9.996417e-01
T_03: -4.756270e-01 5.296617e-03 -5.437198e-03
S_rect_03: 1.224000e+03 3.700000e+02
R_rect_03: 9.998134e-01 -6.606294e-03 1.815174e-02 6.637329e-03 9.999766e-01 -1.650024e-03 -1.814042e-02 1.770195e-03 9.998339e-01
P_rect_03: 7.070493e+02 0.000000e+00 6.040814e+02 -3.341081e+02 0.000000e+00 7.070493e+02 1.805066e+02 2.330660e+00 0.000000e+00 0.000000e+00 1.000000e+00 3.201153e-03
"""


def left_color_camera(text: str = KITTI_CALIB_CAM_TO_CAM_TXT) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics of the left colour camera (image_02) at the calibration's rectified size, read
    as the KITTI reader reads the file (:mod:`hiacc_jax.data.kitti_layout`).

    Returns: (K (3, 3) float64 = P_rect_02[:, :3], (H, W) = S_rect_02 reversed, pixels).
    """
    calib = parse_calib_text(text, "<calibration text>")
    k = calib_p_rect_02(calib, "<calibration text>")[:, :3].copy()
    return k, calib_s_rect_02(calib, "<calibration text>")


def kitti_camera(scale: float = 1.0) -> tuple[np.ndarray, tuple[int, int]]:
    """K (3, 3) and (H, W) of the real calibration's left colour camera, optionally resized.

    For scale != 1 the image is (round(H·scale), round(W·scale)) and K is rescaled pixel-centre
    consistently: ``f' = f·s``, ``c' = (c + 0.5)·s - 0.5`` per axis, with s = W'/W (resp. H'/H)."""
    K, (h, w) = left_color_camera()
    if scale == 1.0:
        return K, (h, w)
    if not 0 < scale <= 4:
        raise ValueError(f"ground scale {scale} must be in (0, 4]")
    h2, w2 = max(int(round(h * scale)), 8), max(int(round(w * scale)), 8)
    K = K.copy()
    for axis, s in ((0, w2 / w), (1, h2 / h)):
        K[axis, axis] *= s
        K[axis, 2] = (K[axis, 2] + 0.5) * s - 0.5
    return K, (h2, w2)


def calibration_text(scale: float = 1.0) -> str:
    """The ``calib_cam_to_cam.txt`` written per day: the real file for scale 1; otherwise the real
    file with P_rect_02 and S_rect_02 rewritten for the resized ground image (`kitti_camera`)."""
    if scale == 1.0:
        return KITTI_CALIB_CAM_TO_CAM_TXT
    K, (h, w) = kitti_camera(scale)
    lines = []
    for line in KITTI_CALIB_CAM_TO_CAM_TXT.splitlines():
        key = line.split(":")[0]
        if key == "S_rect_02":
            line = f"S_rect_02: {float(w):e} {float(h):e}"
        elif key == "P_rect_02":
            p = np.array([float(t) for t in line.split(":")[1].split()]).reshape(3, 4)
            t = p[:, 3].copy()
            for axis, s in ((0, K[0, 0] / p[0, 0]), (1, K[1, 1] / p[1, 1])):
                t[axis] = t[axis] * s + (K[axis, 2] - p[axis, 2] * s) * t[2]
            p[:, :3] = K
            p[:, 3] = t
            line = "P_rect_02: " + " ".join(f"{v:e}" for v in p.ravel())
        lines.append(line)
    return "\n".join(lines) + "\n"
