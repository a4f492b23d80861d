"""Reads a run's TensorBoard event files with tensorboard's own readers and prints them as JSON.

Not a fixture generator (CI runs every `*_reference.py` as one): `crates/train/tests/tensorboard.rs`
runs it on the `out_dir/tb/` folder of a tiny `lgaa-train` run and compares what TensorBoard sees
with `metrics.jsonl`.

    python read_tensorboard.py RUN/tb

Output: {"files": [{"name", "file_version", "events", "steps": [...]}, ...] per event file in
name order (tensorboard's `event_file_loader`, which checks every record's CRCs),
"scalars": {tag: [[step, value], ...]} and "images": {tag: [{"step", "width", "height",
"png_bytes"}]} as `EventAccumulator` serves them (after its purge of steps a restarted run
rewrote).
"""

import json
import os
import sys

from tensorboard.backend.event_processing import event_accumulator, event_file_loader


def main():
    logdir = sys.argv[1]
    files = []
    for name in sorted(os.listdir(logdir)):
        if "tfevents" not in name:
            continue
        loader = event_file_loader.EventFileLoader(os.path.join(logdir, name))
        events = list(loader.Load())
        files.append(
            {
                "name": name,
                "file_version": events[0].file_version if events else None,
                "events": len(events),
                "steps": [e.step for e in events if e.HasField("summary")],
                "session_starts": [
                    e.step
                    for e in events
                    if e.HasField("session_log") and e.session_log.status == 1
                ],
            }
        )
    acc = event_accumulator.EventAccumulator(
        logdir, size_guidance={event_accumulator.SCALARS: 0, event_accumulator.IMAGES: 0}
    )
    acc.Reload()
    tags = acc.Tags()
    scalars = {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in tags["scalars"]}
    images = {
        t: [
            {
                "step": e.step,
                "width": e.width,
                "height": e.height,
                "png_bytes": len(e.encoded_image_string),
                "png_signature": e.encoded_image_string[:8].hex(),
            }
            for e in acc.Images(t)
        ]
        for t in tags["images"]
    }
    print(json.dumps({"files": files, "scalars": scalars, "images": images}))


if __name__ == "__main__":
    main()
