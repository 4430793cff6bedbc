"""The Python package's overhead against the command line on the demo phantom.

    python crates/calcmesh-py/bench.py [--runs 5] [--cli PATH]

Writes the demo's phantom (seed 0, default preset), then times, in turn A B A B ...
after one warm-up each:

  A  `calcmesh -q run --image ... --heart ... --out ...`      (the CLI, one process)
  B  `python -c "import calcmesh; calcmesh.run(...)"`         (the same files, one process)

and prints the median wall time of each and the median of the pair-by-pair ratios B/A.
The CLI also draws report.html's pictures, which `calcmesh.run` does not, so B/A below 1
is possible; the second figure isolates the binding: in one process, the wall time of
`calcmesh.calcify` on the arrays minus the time the pipeline itself reports for its
stages (`report["timings"]`), as a share of that wall time (array checks and copies,
the GIL hand-over, logging, wrapping the result).
"""

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import calcmesh

RUN = "import calcmesh, sys; calcmesh.run(sys.argv[1], sys.argv[2], sys.argv[3], progress=False)"


def find_cli(given):
    if given:
        return given
    target = Path(os.environ.get("CARGO_TARGET_DIR", Path(__file__).resolve().parents[2] / "target"))
    for c in (target / "release" / "calcmesh", shutil.which("calcmesh")):
        if c and Path(c).is_file():
            return str(c)
    sys.exit("no calcmesh binary: cargo build --release -p calcmesh, or pass --cli")


def wall(cmd):
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cli", help="the calcmesh binary (default: the target folder's release build)")
    args = ap.parse_args()
    cli = find_cli(args.cli)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        ph = calcmesh.phantom()
        ph.write(d / "phantom")
        image, heart = str(d / "phantom" / "image.nii.gz"), str(d / "phantom" / "heart.inp")
        a = [cli, "-q", "run", "--image", image, "--heart", heart, "--out", str(d / "a")]
        b = [sys.executable, "-c", RUN, image, heart, str(d / "b")]
        wall(a), wall(b)
        pairs = [(wall(a), wall(b)) for _ in range(args.runs)]
        ta, tb = statistics.median(p[0] for p in pairs), statistics.median(p[1] for p in pairs)
        ratio = statistics.median(p[1] / p[0] for p in pairs)
        print(f"CLI run        median {ta:.3f} s  (min {min(p[0] for p in pairs):.3f}, max {max(p[0] for p in pairs):.3f})")
        print(f"calcmesh.run   median {tb:.3f} s  (min {min(p[1] for p in pairs):.3f}, max {max(p[1] for p in pairs):.3f})")
        print(f"ratio python/CLI, median of {args.runs} pairs: {ratio:.3f} ({100 * (ratio - 1):+.1f} % of the CLI's wall time)")
        shares = []
        for _ in range(args.runs):
            t = time.perf_counter()
            r = calcmesh.calcify(**ph, progress=False)
            total = time.perf_counter() - t
            inside = sum(s["seconds"] for s in r.report["timings"])
            shares.append((total - inside) / total)
        print(f"calcify: outside the pipeline's stages, median {100 * statistics.median(shares):.2f} % of its wall time")


if __name__ == "__main__":
    main()
