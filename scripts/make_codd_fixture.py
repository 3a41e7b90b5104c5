#!/usr/bin/env python3
"""Writes a small CODD snippet exactly as CODD's generator does (genSnippet.py: h5py create_dataset
with compression='gzip', compression_opts=9, automatic chunking; float16 point clouds zero-padded to
50 000 points; float32 poses as x, y, z, pitch, yaw, roll in degrees).

The file is a test fixture for the Rust CODD reader: shared/datasets/tests/fixtures/m7v3p2s42.hdf5.
Run: python3 scripts/make_codd_fixture.py  (needs h5py and numpy)."""
import sys
import h5py
import numpy as np

out = sys.argv[1] if len(sys.argv) > 1 else "shared/datasets/tests/fixtures/m7v3p2s42.hdf5"
frames, vehicles, peds, n = 2, 3, 2, 50000
rng = np.random.default_rng(42)
pc = np.zeros((frames, vehicles, n, 4), dtype=np.float16)
counts = [[1200, 800, 0], [1500, 1000, 300]]  # vehicle 2 sees nothing in frame 0
for f in range(frames):
    for v in range(vehicles):
        k = counts[f][v]
        r = rng.uniform(2, 60, k)
        a = rng.uniform(-np.pi, np.pi, k)
        pts = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-2, 1, k), np.exp(-0.004 * r)], axis=1)
        pc[f, v, :k] = pts.astype(np.float16)
pose = np.array([[[10.0, 5.0, 2.1, 0.0, 30.0, 0.0], [22.0, 9.0, 2.2, 1.0, -60.0, 0.5], [60.0, 0.0, 2.0, 0.0, 0.0, 0.0]],
                 [[11.0, 5.5, 2.1, 0.0, 31.0, 0.0], [23.0, 8.0, 2.2, 1.5, -58.0, 0.2], [40.0, 1.0, 2.0, -0.5, 90.0, 1.0]]],
                dtype=np.float32)
vbb = np.zeros((frames, vehicles, 8), dtype=np.float32)
vbb[..., :2] = pose[..., :2]
vbb[..., 3] = pose[..., 4]
vbb[..., 5:] = [4.4, 1.9, 1.5]
pbb = np.zeros((frames, peds, 8), dtype=np.float32)
with h5py.File(out, "w") as h:
    h.create_dataset("point_cloud", data=pc, compression="gzip", compression_opts=9)
    h.create_dataset("lidar_pose", data=pose, compression="gzip", compression_opts=9)
    h.create_dataset("vehicle_boundingbox", data=vbb, compression="gzip", compression_opts=9)
    h.create_dataset("pedestrian_boundingbox", data=pbb, compression="gzip", compression_opts=9)
# the expected values, for the Rust test: per (frame, vehicle) point count and the f64 sum of x
sums = [[float(pc[f, v, : counts[f][v], 0].astype(np.float64).sum()) for v in range(vehicles)] for f in range(frames)]
print("counts", counts)
print("sum_x", sums)
