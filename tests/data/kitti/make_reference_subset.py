"""Build `reference_data_subset.npz` (≤ 1.5 MB) from the reference dump's `data/*` arrays.

    python tests/data/kitti/make_reference_subset.py /work/shared/parity/peer_dump.npz

Kept unchanged: the raw satellite tile (512², what the alignment reads), yaw, P_rect_02, the list
offsets, labels and K. Kept as subsets of pixels (no resampling, values exactly the dump's):
* the reference's aligned satellite images at every SAT_STRIDE-th row and column;
* a full-height band of raw ground columns [RAW_COL0, RAW_COL1) and the reference's resized ground
  image at output columns [OUT_COL0, OUT_COL1), whose resize footprint (PIL antialiased bilinear
  support ≤ 2·1242/1024 px, OpenCV INTER_AREA 1242/1024 px) lies inside the band with a ≥ 3 px
  margin; the test pastes the band into a black 375×1242 frame and compares those columns only.
"""

import io
import sys

import numpy as np

SAT_STRIDE = 4
RAW_COL0, RAW_COL1 = 400, 720
SCALE = 1242 / 1024
OUT_COL0 = int(np.ceil(RAW_COL0 / SCALE)) + 3
OUT_COL1 = int(np.floor(RAW_COL1 / SCALE)) - 3


def main(dump_path: str, out_path: str) -> None:
    dump = np.load(dump_path)
    subset = {
        "raw_sat_hwc": dump["data/raw_sat_hwc"],
        "yaw_rad": dump["data/yaw_rad"],
        "P_rect_02": dump["data/P_rect_02"],
        "list_offsets": dump["data/list_offsets"],
        "labels": dump["data/labels"],
        "K": dump["data/K"],
        "sat_stride": np.int32(SAT_STRIDE),
        "sat_u8_chw_strided": dump["data/sat_u8_chw"][:, :, ::SAT_STRIDE, ::SAT_STRIDE],
        "raw_grd_hw": np.array(dump["data/raw_grd_hwc"].shape[:2], np.int32),
        "raw_grd_cols": np.array([RAW_COL0, RAW_COL1], np.int32),
        "raw_grd_band_hwc": dump["data/raw_grd_hwc"][:, RAW_COL0:RAW_COL1],
        "grd_cols": np.array([OUT_COL0, OUT_COL1], np.int32),
        "grd_u8_chw_cols": dump["data/grd_u8_chw"][:, :, OUT_COL0:OUT_COL1],
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **subset)
    size = len(buffer.getvalue())
    if size > 1_500_000:
        raise SystemExit(f"subset is {size} bytes, over 1.5 MB")
    with open(out_path, "wb") as f:
        f.write(buffer.getvalue())
    print(f"wrote {out_path}: {size} bytes")


if __name__ == "__main__":
    main(
        sys.argv[1],
        sys.argv[2] if len(sys.argv) > 2 else "tests/data/kitti/reference_data_subset.npz",
    )
