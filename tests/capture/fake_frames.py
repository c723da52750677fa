"""A stand-in for capture.run's per-frame pipeline, for tests of everything around it.

``fake_process`` replaces ``CaptureRun.process``: in about ``DELAY`` seconds it returns a frame
record on the run's rectified grid whose values follow from the frame's cam0 image bytes, so a
changed image gives a changed result, and the same images give the same result every time.
"""

import hashlib
import time

import numpy as np

from capture import outputs

DELAY = 0.0


def fake_process(self, k, tm):
    cap = self.capture
    data = cap.frame_paths[cap.rig.cameras[0].name][k].read_bytes()
    seed = int.from_bytes(hashlib.sha256(data).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    if DELAY:
        time.sleep(DELAY)
    H, W = self.rect.shape
    n = 6
    points = rng.normal(size=(H, W, 3)).astype(np.float32)
    rec = outputs.frame_record(
        points=points, uv=rng.uniform(size=(H, W, 2)), mask=np.ones((H, W), bool),
        disparity_raw=np.full((H, W), 4.0), disparity=np.full((H, W), 4.0),
        feat_pixel=rng.uniform(0, 40, (n, 2)), feat_uv=rng.uniform(size=(n, 2)), feat_xyz=rng.normal(size=(n, 3)),
        feat_seed_group=np.zeros(n), feat_ref_index=np.arange(n),
        counts={"visible_area": H * W, "initial": n, "matched": n, "verified": n},
        timings={"read": 0.0}, frame_number=int(cap.frame_numbers[k]), frame_time=float(cap.frame_times[k]))
    rec["options"] = np.array(self.options.signature())
    return rec, {}
