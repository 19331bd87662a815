#!/usr/bin/env python3
"""Long-run mutation fuzzer over the Python file readers (see README.md in this folder).

    python3 tests/fuzz/fuzz_readers.py --iterations 20000 --seed 1 [--reader target] [--save-findings DIR]

Prints, per reader: inputs tried, accepted, rejected cleanly, unexpected
exceptions / invariant violations (findings).  Exit code 1 if any finding.
Findings are written to DIR (default tests/fuzz/findings/) as
``<reader>-<n>.bin`` + ``.txt`` (the verdict), ready to move into
tests/corpus/<reader>/ once fixed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))

import readers_fuzz as rf  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reader", action="append", help="reader name (repeatable; default: all)")
    ap.add_argument("--iterations", type=int, default=5000, help="generated inputs per reader (default 5000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-special", action="store_true", help="skip the hand-made hostile inputs (alias bombs, ...)")
    ap.add_argument("--save-findings", default=os.path.join(HERE, "findings"))
    args = ap.parse_args(argv)
    try:
        import extra_readers  # noqa: F401  (board specs, image decoding: registers more readers once they exist)
    except ImportError:
        pass
    rf.reader("target")  # fill the registry
    names = args.reader or list(rf.READERS)
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    total = 0
    with tempfile.TemporaryDirectory() as work:
        for name in names:
            t0 = time.time()
            bar = tqdm(total=args.iterations, desc=name, unit="input") if tqdm else None
            st = rf.fuzz(name, args.iterations, args.seed, work, extra_inputs=() if args.no_special else rf.special_inputs(name),
                         progress=bar.update if bar else None)
            if bar:
                bar.close()
            print(st.line(name) + f"  [{time.time() - t0:.0f} s]", flush=True)
            if st.findings:
                os.makedirs(args.save_findings, exist_ok=True)
                for n, (data, v) in enumerate(st.findings):
                    base = os.path.join(args.save_findings, f"{name}-{n}")
                    with open(base + ".bin", "wb") as fh:
                        fh.write(data)
                    with open(base + ".txt", "w") as fh:
                        fh.write(v.detail + "\n")
                    if n < 5:
                        print(f"  finding {n}: {v.detail.splitlines()[0]}")
            total += len(st.findings)
    return 1 if total else 0


if __name__ == "__main__":
    sys.exit(main())
