"""What an MCAP recording of camera frames costs, as one JSON object: write and read time per frame, bytes per frame.

Renders ``--frames`` 1280x720 frames as the sim does (plate tilting, puck rolling)
and, for each frame format (raw: foxglove.RawImage; png and jpeg: foxglove.CompressedImage),
converts and writes them into an in-memory MCAP the way ``softstewart record`` does
(zstd chunks at the recorder's level), then reads them back the way ``softstewart replay`` does. Each time is
also given as a ratio to this machine's roofline for the same bytes in the same run:
one memcpy of a frame (``copy_ms``), the least any recorder must spend on it.
The sim makes 60 frames a second, so a format keeps up on one core while
``write_ms`` stays under ~16 ms; it leaves the control loop its share while far below.
``mb_per_min`` is what a recording's frames take at 60 Hz (every frame) and at
``--frame-hz`` (`just up record=1` keeps 10 a second); jpeg, being lossy, also gives
its largest and mean pixel error.

    .venv/bin/python bench/bench_recorder.py [--frames 120]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.procstat import cpu_model  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--frame-hz", type=float, default=10.0, help="the thinned rate mb_per_min is also given at")
    a = p.parse_args(argv)

    import cv2
    import numpy as np
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from services.recorder import mcapio
    from services.recorder.service import use_fast_zstd
    from services.sim.render import Renderer
    from shared import schemas as s
    from shared.config import load_config

    cv2.setNumThreads(1)
    use_fast_zstd()  # as `softstewart record` writes
    cfg = load_config()
    r = Renderer(cfg, seed=0)
    frames = []
    for i in range(a.frames):
        t = i / 60
        rpy = (0.08 * math.sin(t), 0.08 * math.cos(0.7 * t), 0.0)
        img = r.render(rpy, (0.1 * math.sin(2 * t), 0.08 * math.cos(3 * t)))
        frames.append(s.Frame(seq=i + 1, stamp_ns=i, capture_stamp_ns=1_000_000_000 + i * 16_666_667,
                              width=img.shape[1], height=img.shape[0], data=img.tobytes()))
    nbytes = len(frames[0].data)
    buf = np.frombuffer(frames[0].data, np.uint8)
    t0 = time.perf_counter()
    for _ in range(50):
        buf.copy()
    copy_ms = (time.perf_counter() - t0) / 50 * 1e3

    out = {"bench": "recorder", "cpu": cpu_model(), "cores": os.cpu_count(), "load_avg": os.getloadavg(),
           "frames": a.frames, "frame_bytes": nbytes, "copy_ms": round(copy_ms, 3), "formats": {}}
    for fmt in mcapio.FRAME_FORMATS:
        f = io.BytesIO()
        w = Writer(f)
        w.start(profile="", library="softstewart")
        name, schema = mcapio.schema("frame", fmt)
        ch = w.register_channel("frame", mcapio.ENCODING, w.register_schema(name, "jsonschema", schema))
        t0 = time.perf_counter()
        for fr in frames:
            w.add_message(ch, log_time=fr.capture_stamp_ns, data=mcapio.encode("frame", fr, fmt),
                          publish_time=fr.stamp_ns, sequence=fr.seq)
        w.finish()
        write_ms = (time.perf_counter() - t0) / a.frames * 1e3
        size = f.tell()
        f.seek(0)
        t0 = time.perf_counter()
        back = [mcapio.decode("frame", m.data) for _, _, m in make_reader(f).iter_messages()]
        read_ms = (time.perf_counter() - t0) / a.frames * 1e3
        per_frame = size / a.frames
        row = {}
        if fmt == "jpeg":
            err = [np.abs(np.frombuffer(b.data, np.uint8).astype(np.int16) - np.frombuffer(fr.data, np.uint8))
                   for b, fr in zip(back, frames, strict=True)]
            row = {"quality": mcapio.JPEG_QUALITY, "max_pixel_error": int(max(e.max() for e in err)),
                   "mean_pixel_error": round(float(np.mean([e.mean() for e in err])), 2)}
        else:
            assert [b.data for b in back] == [fr.data for fr in frames], f"{fmt} is not lossless"
        out["formats"][fmt] = {**row,
            "write_ms": round(write_ms, 2), "read_ms": round(read_ms, 2),
            "write_x_copy": round(write_ms / copy_ms, 1), "read_x_copy": round(read_ms / copy_ms, 1),
            "bytes_per_frame": size // a.frames, "ratio_to_raw": round(size / a.frames / nbytes, 3),
            "cores_at_60_fps": round(60 * write_ms / 1e3, 2),
            "mb_per_min": {"60_hz": round(per_frame * 60 * 60 / 1e6, 1),
                           f"{a.frame_hz:g}_hz": round(per_frame * a.frame_hz * 60 / 1e6, 1)},
        }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
