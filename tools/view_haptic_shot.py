"""docs/view_haptic.png: a haptic session in the live view, screenshot by a headless chromium.

Runs ``warp-rheo haptic scenes/haptic_poke.toml --view --port 0`` with the scripted device (``press_slide``, the
lockstep clock so that the session does not depend on this machine's load, stretched to ``--duration`` s), opens
the printed URL in headless chromium, waits until the page's status says the session has reached ``--at`` s (the
slide over the dimple), and writes the screenshot (PNG)::

    python tools/view_haptic_shot.py --out docs/view_haptic.png
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_rheo.view.browser import HeadlessChromium  # noqa: E402

HIDE_TOAST = "document.querySelectorAll('[class*=Notification]').forEach(e => e.remove())"
STATUS_TIME = r"step\D*(\d+)\s+t\s+([0-9.]+)\s*s"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=str(ROOT / "scenes" / "haptic_poke.toml"))
    p.add_argument("--duration", type=float, default=40.0, help="[s] the session (press_slide stretched to it)")
    p.add_argument("--at", type=float, default=21.0, help="[s] session time of the screenshot")
    p.add_argument("--size", default="900x560")
    p.add_argument("--out", default=str(ROOT / "docs" / "view_haptic.png"))
    a = p.parse_args(argv)
    w, h = (int(x) for x in a.size.split("x"))
    cmd = [sys.executable, "-m", "warp_rheo", "haptic", a.scene, "--view", "--port", "0", "--no-compare",
           "--clock", "lockstep", "--no-rt", "--script", "press_slide", "--duration", str(a.duration),
           "--out", str(Path("out") / "view_haptic")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines: list[str] = []
    for stream in (proc.stdout, proc.stderr):
        threading.Thread(target=lambda s=stream: lines.extend(s), daemon=True).start()
    try:
        url = None
        end = time.monotonic() + 120
        while url is None and time.monotonic() < end and proc.poll() is None:
            m = re.search(r"warp-rheo view: (http://\S+)", "".join(lines))
            url = m.group(1) if m else None
            time.sleep(0.1)
        if url is None:
            print("no URL from warp-rheo haptic --view:\n" + "".join(lines), file=sys.stderr)
            return 1
        with HeadlessChromium(url, size=(w, h), timeout=60) as b:
            t = 0.0
            while t < a.at and proc.poll() is None:
                m = re.search(STATUS_TIME, b.evaluate("document.body.innerText") or "")
                t = float(m.group(2)) if m else 0.0
                time.sleep(0.2)
            b.evaluate(HIDE_TOAST)
            png = b.screenshot(timeout=120)
        print(f"session time {t:.2f} s")
    finally:
        proc.wait(timeout=300)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    print(f"-> {out} ({out.stat().st_size / 1e3:.0f} kB); warp-rheo haptic exited {proc.returncode}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
