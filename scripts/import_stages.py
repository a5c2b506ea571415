"""Copy one task's finished reproduction stages from one work folder into another's ledger.

    python scripts/import_stages.py runs/cpu runs/cpu_libccd/cpu --task usb
    python scripts/import_stages.py results/cpu/ledger runs/cpu --task usb   # a ledger copy, on a new machine

Refused when the task's physics differs between the folders' simulators (``simulator_for``): usb (boxes) may
move from a native-CCD folder to a libccd one, two_pin (round pins) may not. The imported outputs still point
into the source folder.
"""

import argparse
from pathlib import Path

from terdagger.experiments.reproduce import import_stages


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="work folder holding stages.json (e.g. runs/cpu)")
    p.add_argument("dst", type=Path, help="work folder to continue in (e.g. runs/cpu_libccd/cpu)")
    p.add_argument("--task", required=True)
    args = p.parse_args()
    names = import_stages(args.src, args.dst, args.task)
    print(f"imported {len(names)} stage(s) of {args.task}: {', '.join(names) or '-'}")


if __name__ == "__main__":
    main()
