"""Peak memory of a long run: `turret-stab run` of the Fig. 5 scenario for 10 simulated minutes.

    python benchmarks/long_run_memory.py [--minutes 10] [--no-recording]

Runs the CLI under ``/usr/bin/time -v`` (6 million steps at 1e-4 s for 10 minutes) and prints
the peak resident memory, wall time and output sizes. Not a test: it asserts nothing.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    parser.add_argument("--no-recording", action="store_true", help="run without the .rrd recording")
    args = parser.parse_args()
    if not Path("/usr/bin/time").exists():
        print("needs /usr/bin/time (Debian package 'time')", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="turret_stab_memory_"))
    try:
        duration = args.minutes * 60.0
        text = (ROOT / "scenarios" / "paper_fig5.toml").read_text()
        scenario = work / "long.toml"
        scenario.write_text(text.replace("duration = 10.0", f"duration = {duration}"))
        out = work / "out"
        cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "turret_stab", "run", str(scenario), "--out", str(out)]
        if args.no_recording:
            cmd.append("--no-recording")
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            print(proc.stdout, proc.stderr, file=sys.stderr)
            return proc.returncode
        peak_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
        wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", proc.stderr).group(1)
        print(
            f"simulated {duration:g} s ({round(duration / 1e-4):,} steps at 1e-4 s), recording: {not args.no_recording}"
        )
        print(f"peak resident memory: {peak_kb / 1024:.0f} MB")
        print(f"wall time: {wall}")
        for f in sorted(out.iterdir()):
            print(f"  {f.name}: {f.stat().st_size / 1e6:.1f} MB")
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
