"""The dashboard's picture in the documentation (docs/images/dashboard.png): the bundled EARLY-LSTM
driving the simulated test hall with the dashboard served, seen by headless Chromium.

    python scripts/dashboard_screenshot.py [--out docs/images/dashboard.png]
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "dashboard.png")
    parser.add_argument("--seconds", type=float, default=12.0, help="driving before the picture")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from edge.sim.expert import TRAINING_DUTY

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    model = ROOT / "edge" / "sim" / "models" / "early-lstm.onnx"
    run = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "--model", str(model), "--sim", "test-hall", "--laps", "1",
         "--duty", str(TRAINING_DUTY), "--dashboard", str(port)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        url = f"http://127.0.0.1:{port}/"
        for _ in range(100):
            try:
                urllib.request.urlopen(url + "state", timeout=1).read()
                break
            except OSError:
                time.sleep(0.3)
        with sync_playwright() as driver:
            browser = driver.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url)
            page.wait_for_timeout(args.seconds * 1000)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out), full_page=True)
            browser.close()
    finally:
        run.terminate()
        run.wait(timeout=10)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
