"""The Dagster UI as a user opens it, checked in a real headless browser.

On a data root where scenes were processed by ``umi run`` (``make demo``, say), this starts ``dagster dev`` (the
webserver and the daemon, so the sensors tick), opens the asset pages of ``localized_trajectories``,
``filtered_episodes``, ``policy_evaluation`` and ``trained_checkpoint`` in Debian's Chromium through Playwright,
counts the metadata pictures that rendered (a decoded ``data:`` image, width > 0), saves a screenshot of each
page, waits past the folder sensor's first ticks and checks that opening the UI launched no scene run.

    UMI_DATA=umi_data .venv/bin/python benchmarks/dagster_ui.py --out ui_shots

Needs ``/usr/bin/chromium`` (``apt-get install chromium``) and ``pip install playwright`` (no browser download:
Playwright drives the system Chromium). Exit status 1 when a page shows no picture or a run was launched.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from umi_ops import names

REPO = Path(__file__).resolve().parent.parent
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
#: asset -> the pictures its page must show (at least this many rendered images)
LINEAGE_ASSETS = names.ASSETS  # every asset, as the lineage graph should draw them
PAGES = {"localized_trajectories": 1, "filtered_episodes": 1, "trained_checkpoint": 1, "policy_evaluation": 1}


def _scene_runs(home: Path) -> int:
    from dagster import DagsterInstance, RunsFilter

    os.environ["DAGSTER_HOME"] = str(home)
    with DagsterInstance.get() as instance:
        return len(instance.get_run_records(RunsFilter(job_name="scene_job")))


def _wait_http(url: str, timeout_s: float) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(2)
    raise TimeoutError(f"{url} did not answer in {timeout_s:.0f} s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("ui_shots"), help="folder for the screenshots and report.json")
    ap.add_argument("--port", type=int, default=3071)
    ap.add_argument("--partition", default=None, help="scene whose partitioned pages to open (default: the first)")
    ap.add_argument("--wait-s", type=float, default=90.0, help="how long the daemon ticks before runs are counted")
    args = ap.parse_args()
    root = Path(os.environ.get("UMI_DATA", "umi_data")).resolve()
    home = Path(os.environ.get("DAGSTER_HOME") or root / "dagster_home").resolve()
    scene = args.partition or min(p.name for p in (root / "sessions").iterdir() if p.is_dir())
    before = _scene_runs(home)
    env = {**os.environ, "UMI_DATA": str(root), "DAGSTER_HOME": str(home)}
    args.out.mkdir(parents=True, exist_ok=True)
    log = open(args.out / "dagster_dev.log", "w")  # noqa: SIM115 - closed in the finally below
    dev = subprocess.Popen([str(Path(sys.executable).parent / "dagster"), "dev", "-w", str(REPO / "workspace.yaml"),
                            "-p", str(args.port)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                           start_new_session=True)
    t_start = time.time()
    report: dict[str, object] = {"scene": scene, "pages": {}}
    ok = True
    try:
        base = f"http://127.0.0.1:{args.port}"
        _wait_http(base + "/server_info", 180)
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1500, "height": 1100})
            for asset, need in PAGES.items():
                part = f"&partition={scene}" if asset in ("localized_trajectories", "filtered_episodes") else ""
                page.goto(f"{base}/assets/{asset}?view=events{part}", wait_until="networkidle", timeout=120_000)
                page.wait_for_timeout(4000)
                skip = page.get_by_role("button", name="Skip")  # the first visit's newsletter dialog
                if skip.count():
                    skip.first.click()
                    page.wait_for_timeout(500)
                never = page.locator("text=Never materialized").count()
                page.screenshot(path=str(args.out / f"{asset}.png"), full_page=True)
                # A markdown value is one click away ("[Show Markdown]" opens it in a dialog): open each, count
                # the pictures that rendered there, screenshot the first.
                shown, broken = [], []
                buttons = page.get_by_text("[Show Markdown]", exact=True)
                for k in range(buttons.count()):
                    buttons.nth(k).click()
                    page.wait_for_timeout(1500)
                    dialog = page.locator("[role=dialog]").last
                    shown += dialog.evaluate("d => Array.from(d.querySelectorAll('img')).filter(i => "
                                             "i.src.startsWith('data:image/') && i.complete && i.naturalWidth > 0)"
                                             ".map(i => [i.alt, i.naturalWidth])")
                    broken += dialog.evaluate("d => Array.from(d.querySelectorAll('img')).filter(i => i.complete && "
                                              "i.naturalWidth === 0).map(i => i.alt || i.src.slice(0, 40))")
                    if k == 0:
                        page.screenshot(path=str(args.out / f"{asset}_markdown.png"))
                    page.keyboard.press("Escape")
                    page.wait_for_timeout(500)
                report["pages"][asset] = {"pictures": shown, "broken": broken, "never_materialized": never}  # type: ignore[index]
                good = len(shown) >= need and not broken and not never
                ok &= good
                print(f"{asset}: {len(shown)} picture(s) rendered {[a for a, _ in shown]}, {len(broken)} broken"
                      f"{', NEVER MATERIALIZED' if never else ''} -> {'ok' if good else 'FAIL'}", flush=True)
            # The global lineage graph: as it first opens (Dagster collapses every group), and through the link
            # `umi ui` prints (every group expanded).
            from pipelines.cli import lineage_link

            for name, url in (("lineage", "/asset-groups"), ("lineage_expanded", lineage_link())):
                page.goto(base + url, wait_until="networkidle", timeout=120_000)
                page.wait_for_timeout(5000)
                page.screenshot(path=str(args.out / f"{name}.png"))
                drawn = page.evaluate("""names => {  // a node shows its name, or a long one cut in the middle
                    const texts = Array.from(document.querySelectorAll('div, span')).map(e => e.textContent.trim());
                    return names.filter(a => texts.some(t => t === a || (t.length < a.length + 3 &&
                        t.startsWith(a.slice(0, 4)) && t.endsWith(a.slice(-8)) && /(\\.\\.\\.|\u2026)/.test(t))));
                }""", list(LINEAGE_ASSETS))
                report[f"{name}_assets_drawn"] = drawn
                print(f"{name} ({url}): {len(drawn)}/{len(LINEAGE_ASSETS)} assets drawn", flush=True)
            ok &= len(report["lineage_expanded_assets_drawn"]) == len(LINEAGE_ASSETS)  # type: ignore[arg-type]
            browser.close()
        rest = args.wait_s - (time.time() - t_start)
        if rest > 0:
            print(f"waiting {rest:.0f} s for the daemon's sensor ticks ...", flush=True)
            time.sleep(rest)
    finally:
        os.killpg(dev.pid, signal.SIGTERM)
        try:
            dev.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(dev.pid, signal.SIGKILL)
        log.close()
    after = _scene_runs(home)
    report["scene_runs_before"], report["scene_runs_after"] = before, after
    ok &= after == before
    print(f"scene runs: {before} before opening the UI, {after} after {args.wait_s:.0f} s of sensor ticks -> "
          f"{'ok' if after == before else 'FAIL: the UI launched a scene run'}")
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
