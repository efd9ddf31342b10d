"""Pictures of a dataset: `python -m experiments.contact_sheet --data PATH --out DIR`.

Writes DIR/depth_images.png (every distinct object's depth image) and DIR/final_frames.png (the
final frame of representative interactions: per gripper state and object type, a lifted and a
non-lifted one where they exist).
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_sim import dataset, pictures, xla_flags


def main(argv=None) -> int:
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    parser = argparse.ArgumentParser(prog="python -m experiments.contact_sheet",
                                     description="Draw a dataset's depth images and final frames.")
    parser.add_argument("--data", required=True, help="dataset .npz written by experiments.dataset")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--rows", type=int, nargs="*", default=None,
                        help="interactions to render (default: pictures.choose_examples)")
    parser.add_argument("--width", type=int, default=320, help="final frame width (px)")
    parser.add_argument("--height", type=int, default=240, help="final frame height (px)")
    args = parser.parse_args(argv)

    try:
        data = dataset.load(args.data)
    except dataset.DatasetError as e:
        parser.error(str(e))
    os.makedirs(args.out, exist_ok=True)
    depth_path = os.path.join(args.out, "depth_images.png")
    pictures.depth_contact_sheet(data, depth_path)
    print(f"wrote {depth_path}")
    rows = pictures.choose_examples(data) if args.rows is None else args.rows
    if len(rows) == 0:
        print("no valid interactions to render; final_frames.png not written")
        return 1
    frames_path = os.path.join(args.out, "final_frames.png")
    pictures.final_frames(data, rows, frames_path, width=args.width, height=args.height)
    print(f"wrote {frames_path} ({len(rows)} interactions: {list(map(int, rows))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
