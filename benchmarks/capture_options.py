"""Two cameras against three, and temporal coherence off against on, on the same synthetic frames.

python -m benchmarks.capture_options [--configs 2,3,2t,3t] [--frames 20] [--fall-frames 8]
                                     [--folds-frames 6] [--size 1024x768] [--skip ...] [--reuse]
                                     [--out results/capture_pipeline]

Each sequence of benchmarks.capture_pipeline (rendered once, three cameras; ``--reuse`` keeps one
already under --out) is run by capture.run
with every configuration: "2" / "3" cameras (StereoBM on cameras 0-1 / multi-baseline SAD with
camera 2), "t" adds --temporal.  Prints one table per sequence: time per frame, disparity RMS
and holes before filling (raw map, on the mask), dense (u,v) RMS, verified share of detected
(mean and worst frame), precision (pooled and worst frame), (u,v) jitter of slow cloth, mask
recall (worst frame) and parameterised share.  Writes ``--out/options.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.capture_pipeline import SEQUENCES, add_run_arguments, frames_of, sequence
from clothjax import atomic
from capture.run import RunOptions

COLUMNS = (   # (header, summary key, format)
    ("s/frame", None, "{:.2f}"),
    ("disp RMS px", "disparity_raw_rms_px", "{:.3f}"),
    ("holes", "disparity_raw_coverage", "{:.1%}"),
    ("uv RMS mm", "dense_uv_rms_mm", "{:.2f}"),
    ("verified", "verified", "{:.0f}"),
    ("ver/det", "verified_share_of_detected", "{:.1%}"),
    ("worst", "verified_share_of_detected_worst_frame", "{:.1%}"),
    ("precision", "precision", "{:.2%}"),
    ("worst", "precision_worst_frame", "{:.2%}"),
    ("jitter mm", "uv_jitter_mm", "{:.3f}"),
    ("mask worst", "mask_recall_worst_frame", "{:.2%}"),
    ("param.", "parameterised_fraction", "{:.1%}"),
)


def parse_config(text: str) -> RunOptions:
    cams = int(text.rstrip("t"))
    if cams not in (2, 3) or text.rstrip("t") + "t" * text.endswith("t") != text:
        raise argparse.ArgumentTypeError(f"--configs: expected 2, 3, 2t or 3t, got {text!r}")
    return RunOptions(cameras=cams, temporal=text.endswith("t"))


def row(label: str, res: dict) -> list[str]:
    s = res["summary"]
    cells = [label]
    for _, key, fmt in COLUMNS:
        if key is None:
            val = float(np.median(res["seconds_per_frame"]))
        elif key == "disparity_raw_coverage":
            val = 1.0 - s.get(key, np.nan)            # holes = the share of the mask not covered
        else:
            val = s.get(key, np.nan)
        cells.append(fmt.format(val) if np.isfinite(val) else "-")
    return cells


def table(name: str, rows: list[list[str]]) -> str:
    header = ["config"] + [c[0] for c in COLUMNS]
    widths = [max(len(x) for x in col) for col in zip(header, *rows)]
    fmt = lambda r: " | ".join(x.rjust(w) for x, w in zip(r, widths))   # noqa: E731
    return "\n".join([name, fmt(header), "-+-".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.capture_options")
    add_run_arguments(p)
    p.add_argument("--configs", default="2,3,2t,3t")
    p.add_argument("--out", default="results/capture_pipeline")
    a = p.parse_args(argv)
    out = Path(a.out)
    configs = [(c, parse_config(c)) for c in a.configs.split(",")]
    skip = {s for s in a.skip.split(",") if s}
    results, texts = [], []
    for name in SEQUENCES:
        if name in skip:
            continue
        rows = []
        for i, (label, opts) in enumerate(configs):
            res = sequence(name, out, frames=frames_of(a, name), size=a.size, options=opts,
                           reuse=a.reuse or i > 0, label=f"_{label}")
            res["config"] = label
            results.append(res)
            rows.append(row(label, res))
        texts.append(table(f"{name} ({frames_of(a, name)} frames, {a.size[0]}x{a.size[1]})", rows))
        print(texts[-1])
    print("\n" + "\n\n".join(texts))
    atomic.write_json(out / "options.json", results, indent=2)
    print(f"wrote {out / 'options.json'}")


if __name__ == "__main__":
    main()
