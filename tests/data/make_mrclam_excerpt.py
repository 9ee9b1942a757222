"""Cut the test fixture ``tests/data/mrclam6_excerpt`` from MRCLAM Dataset 6.

    python tests/data/make_mrclam_excerpt.py ../shared/data/mrclam/MRCLAM_Dataset6

Every file keeps its four header lines and its data lines byte for byte, up to
``--seconds`` after the dataset's first timestamp (any file's); ``Barcodes.dat`` and
``Landmark_Groundtruth.dat`` are copied whole. The ground truth keeps one sample in
``--truth-every`` (8: about 8 Hz; interpolated at the replay's timesteps it differs
from the full-rate truth by 0.5 mm in the median, 4 mm at most), the last one of the
window always included; odometry and measurements keep every line.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

HERE = Path(__file__).resolve().parent
STATIC = ("Barcodes.dat", "Landmark_Groundtruth.dat")


def data_lines(path: Path) -> tuple[list[bytes], list[bytes]]:
    """The file's header lines (starting with '#') and its data lines, as bytes."""
    lines = path.read_bytes().splitlines(keepends=True)
    header = [line for line in lines if line.lstrip().startswith(b"#")]
    data = [line for line in lines if line.strip() and not line.lstrip().startswith(b"#")]
    return header, data


def first_time(folder: Path) -> float:
    """The earliest timestamp of any robot file."""
    return min(float(data_lines(p)[1][0].split()[0]) for p in sorted(folder.glob("Robot*.dat")))


def cut(lines: list[bytes], end: float, every: int) -> list[bytes]:
    """The lines before time ``end``, one in ``every`` (the last one always kept)."""
    inside = [line for line in lines if float(line.split()[0]) < end]
    kept = inside[::every]
    if inside and kept[-1] is not inside[-1]:
        kept.append(inside[-1])
    return kept


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", type=Path, help="the MRCLAM_Dataset6 folder")
    p.add_argument("--out", type=Path, default=HERE / "mrclam6_excerpt")
    p.add_argument("--seconds", type=float, default=76.0,
                   help="length of the excerpt after the first timestamp (default 76: "
                        "60 s of replay after the latest first odometry command)")
    p.add_argument("--truth-every", type=int, default=8)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in STATIC:
        shutil.copyfile(args.source / name, args.out / name)
    end = first_time(args.source) + args.seconds
    for path in sorted(args.source.glob("Robot*.dat")):
        header, lines = data_lines(path)
        every = args.truth_every if path.name.endswith("_Groundtruth.dat") else 1
        (args.out / path.name).write_bytes(b"".join(header + cut(lines, end, every)))
    total = sum(f.stat().st_size for f in args.out.glob("*.dat"))
    print(f"wrote {args.out} ({total / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
