"""The fixture report opened in headless chromium: tables render, no image is broken.

The page's inline script counts, on load, the images with ``naturalWidth == 0`` and writes the
count into ``document.title`` and ``body[data-broken-images]``; ``--dump-dom`` (with a virtual
time budget so that scripts run) shows both. Skipped where ``/usr/bin/chromium`` is absent
(install it with ``apt-get install -y chromium``).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
RUNS = Path(__file__).parent / "fixtures" / "results"

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium")]


def _chromium(profile: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--disable-dev-shm-usage", "--hide-scrollbars",
           f"--user-data-dir={profile}", "--virtual-time-budget=5000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from reports.html import build

    out = tmp_path_factory.mktemp("browser")
    return build(RUNS, out / "report"), out


def test_tables_render_and_no_image_is_broken(report):
    rep, tmp = report
    res = _chromium(tmp / "profile", "--dump-dom", rep.index.resolve().as_uri())
    assert res.returncode == 0, res.stderr[-2000:]
    dom = res.stdout
    title = re.search(r"<title>(.*?)</title>", dom, re.S).group(1)
    m = re.search(r"images=(\d+) broken=(\d+)", title)
    assert m, f"the page's load script did not run: title={title!r}"
    n_img, broken = int(m.group(1)), int(m.group(2))
    assert broken == 0, f"{broken} of {n_img} images are broken"
    assert n_img == rep.index.read_text().count("<img ")
    assert 'data-broken-images="0"' in dom
    for tid, min_rows in (("table-table1", 20), ("table-table3", 5), ("table-closeloop", 5),
                          ("table-probes", 7), ("table-published-table1", 13)):
        body = re.search(rf'<table[^>]*id="{tid}".*?</table>', dom, re.S)
        assert body, f"table {tid} not in the rendered page"
        assert len(re.findall(r"<tr[ >]", body.group(0))) >= min_rows, tid


def test_screenshot(report):
    rep, tmp = report
    shot = tmp / "shot.png"
    res = _chromium(tmp / "profile2", "--window-size=1280,2400", f"--screenshot={shot}",
                    rep.index.resolve().as_uri())
    assert res.returncode == 0 and shot.exists(), res.stderr[-2000:]
    from PIL import Image

    im = Image.open(shot).convert("RGB")
    assert im.size == (1280, 2400)
    assert len(set(im.resize((64, 120)).getdata())) > 20  # not a blank page
