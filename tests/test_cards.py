"""Scene cards (issue #13 item 2): one figure per scene × controller, the worst scenes first,
linked from TABLES 4-5, one self-contained report.html — checked in headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pandas as pd
import pytest
from typer.testing import CliRunner

import vlmmpc.experiment as E
from vlmmpc.cards import choose_scenes, rank_scenes, row_flags
from vlmmpc.cli import app
from vlmmpc.data.synthetic import generate
from vlmmpc.vlm.fake import ScriptedClient

runner = CliRunner()
GOOD = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
# a 0.5 s horizon, no headway weight and the top speed: the MPC cannot stop at scene-0553's red light
RECKLESS = json.dumps({"N": 5, "Q": 1, "R": 10, "Q_h": 0, "v_d": 20, "h_d": 0.5})
SCENES = ["scene-0061", "scene-0553"]
CONTROLLERS = ["real_world", "mpc", "vlm_mpc"]


@pytest.fixture(scope="module")
def card_run(tmp_path_factory):
    """A run of real_world, mpc and a scripted vlm_mpc (one answer re-asked, one clamped, then
    reckless: a red-light overrun on scene-0553) on two synthetic scenes with camera frames."""
    root = tmp_path_factory.mktemp("synth3img")
    generate(root, n_scenes=3, seed=0)  # scene-0061, scene-0103, scene-0553
    out = tmp_path_factory.mktemp("cardrun")
    answers = ["no idea", GOOD, json.dumps({"N": 50, "Q": 1, "R": 1.5, "Q_h": 2, "v_d": 7, "h_d": 2}), RECKLESS]
    mp = pytest.MonkeyPatch()
    mp.setattr(E, "make_client", lambda v: ScriptedClient(answers + [RECKLESS] * 20, latency_s=0.8))
    try:
        res = runner.invoke(app, ["run", "--config", "configs/vlm_mpc.yaml", "--out", str(out),
                                  "--set", f"scenes.dataroot={root}", "--set", f"scenes.names={json.dumps(SCENES)}",
                                  "--set", "environment.kind=scene_tags", "--set", "mpc.backend=daqp",
                                  "--set", "executor.kind=serial",
                                  "--set", "controllers=[{name: real_world}, {name: mpc}, {name: vlm_mpc}]"])
    finally:
        mp.undo()
    assert res.exit_code == 0, res.output
    return out


def test_rank_flags_first_then_lowest_pet():
    rows = [dict(scene_name="a", controller="mpc", min_pet=3.0, min_headway=2.0, rain=0, night=0, intersection=0),
            dict(scene_name="b", controller="mpc", min_pet=1.0, min_headway=2.0, rain=1, night=0, intersection=1),
            dict(scene_name="c", controller="mpc", min_pet=float("nan"), min_headway=1.0, rain=0, night=1,
                 intersection=0, stop_line_overrun=True),
            dict(scene_name="d", controller="mpc", min_pet=float("nan"), min_headway=0.5, rain=0, night=0,
                 intersection=0)]
    df = pd.DataFrame(rows)
    ranked = rank_scenes(df)
    assert [d["scene"] for d in ranked] == ["c", "b", "a", "d"]
    assert ranked[0]["flags"] == {"mpc": ["red light"]} and ranked[1]["cell"] == 6 and ranked[0]["cell"] == 3
    assert choose_scenes(ranked, 1) == ["c"] and choose_scenes(ranked, 2) == ["c", "b"]
    assert choose_scenes(ranked, 0) == ["c"] and choose_scenes(ranked, None) == ["c", "b", "a", "d"]
    assert row_flags({"collision": "True", "contacts_not_at_fault": 2, "crossing_overrun": False}) == \
        ["collision", "contact"]


def test_cards_for_every_scene_and_controller(card_run):
    for s in SCENES:
        for c in CONTROLLERS:
            assert (card_run / "cards" / f"{s}__{c}.png").stat().st_size > 10_000
    row = json.loads((card_run / "results" / "scene-0553__vlm_mpc.json").read_text())
    assert [o["kind"] for o in row["events"]["overruns"]] == ["stop_line"]  # stored for the card's ▲
    assert "events" not in pd.read_csv(card_run / "metrics.csv").columns
    md = (card_run / "report.md").read_text()
    assert "## Scene cards" in md and "[vlm_mpc](cards/scene-0553__vlm_mpc.png)" in md
    page = (card_run / "report.html").read_text()
    # self-contained: every image is a data URL; the flagged scene comes first
    srcs = re.findall(r"<img [^>]*src='([^']*)'|<img [^>]*src=\"([^\"]*)\"", page)
    assert srcs and all((a or b).startswith("data:image/png;base64,") for a, b in srcs)
    assert page.index("id='scene-scene-0553'") < page.index("id='scene-scene-0061'")
    assert "vlm_mpc: red light" in page
    # TABLE 4's and 5's cells link to their cell's scene list, which links to the cards
    t4 = page[page.index("TABLE 4 — minimum PET (s) — this run"):page.index("TABLE 4 as published")]
    assert "<a href='#cell-S1'>" in t4 and "<a href='#cell-S2'>" in t4
    t5 = page[page.index("TABLE 5 — smoothness"):page.index("TABLE 5 as published")]
    assert "<a href='#cell-S2'>" in t5
    for anchor in ("cell-S1", "cell-S2", "card-scene-0553__vlm_mpc", "card-scene-0061__mpc"):
        assert f"id='{anchor}'" in page


def test_cards_drawn_in_worker_processes_are_the_same_pictures(card_run, tmp_path):
    from vlmmpc.cards import write_cards

    man = json.loads((card_run / "manifest.json").read_text())
    df = pd.read_csv(card_run / "metrics.csv")
    drawn = {}
    for w in (1, 2):
        out = tmp_path / f"run{w}"
        shutil.copytree(card_run, out, ignore=shutil.ignore_patterns("cards"))
        seen = []
        cs = write_cards(out, df, CONTROLLERS, None, man, workers=w,
                         progress=lambda i, n, what: seen.append((i, n)))
        assert len(cs.cards) == len(SCENES) * len(CONTROLLERS) and seen[-1] == (6, 6)
        drawn[w] = {k: p.read_bytes() for k, p in cs.cards.items()}
    assert drawn[1] == drawn[2]


def test_report_scenes_option_keeps_the_worst_and_flagged(card_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(card_run, run)
    shutil.rmtree(run / "cards")
    res = runner.invoke(app, ["report", str(run), "--scenes", "0"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (run / "cards").glob("*.png")) == [f"scene-0553__{c}.png" for c in
                                                                       sorted(CONTROLLERS)]
    page = (run / "report.html").read_text()
    assert "1 of 2 scenes have cards" in page and "scene-0061 (no card" in page
    res = runner.invoke(app, ["report", str(run), "--scenes", "all"])
    assert res.exit_code == 0, res.output
    assert len(list((run / "cards").glob("*.png"))) == 6
    assert runner.invoke(app, ["report", str(run), "--scenes", "many"]).exit_code == 2
    # back to the flagged scene only: the other scene's cards of the run before are removed (they
    # stayed on disk, beside a report that no longer showed them)
    res = runner.invoke(app, ["report", str(run), "--scenes", "0"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (run / "cards").glob("*.png")) == [f"scene-0553__{c}.png" for c in
                                                                       sorted(CONTROLLERS)]


CHECK = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push(String(e.message || (e.target && e.target.alt) || e)), true);
const _err = console.error; console.error = (...a) => { window.__errors.push(a.join(' ')); _err(...a); };
window.addEventListener('load', () => {
  const im = [...document.images];
  const p = document.createElement('pre'); p.id = 'vlmmpc-check';
  p.textContent = JSON.stringify({n: im.length, errors: window.__errors,
    bad: im.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt),
    sizes: im.map(i => [i.naturalWidth, i.naturalHeight])});
  document.body.appendChild(p);
});
</script>"""


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _render(html_path) -> tuple[dict, str]:
    proc = subprocess.run([_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                           "--v=0", "--virtual-time-budget=10000", "--dump-dom", html_path.as_uri()],
                          capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="vlmmpc-check">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"the page did not load in Chromium: {proc.stderr[-2000:]}"
    import html as H

    return json.loads(H.unescape(m.group(1))), proc.stderr


@pytest.mark.skipif(_chromium() is None, reason="Chromium is not installed (`apt-get install -y chromium`): "
                                                "report.html is not checked in a browser")
def test_report_html_renders_in_headless_chromium(card_run, tmp_path):
    page = (card_run / "report.html").read_text()
    probe = tmp_path / "report_checked.html"
    probe.write_text(page.replace("<head>", "<head>" + CHECK, 1))
    res, stderr = _render(probe)
    n_img = page.count("<img ")
    assert res["n"] == n_img >= 6 + 2  # six cards, Fig. 7 and Fig. 8
    assert res["bad"] == [] and res["errors"] == [], res
    assert all(w > 500 and h > 300 for w, h in res["sizes"][-6:])  # the cards decoded at full size
    assert "CONSOLE" not in stderr, stderr
    # the check itself sees a broken image and a console error
    broken = tmp_path / "broken.html"
    broken.write_text(probe.read_text().replace(
        "</body>", "<img alt='broken' src='data:image/png;base64,AAAA'><script>console.error('boom')</script></body>"))
    res, _ = _render(broken)
    assert res["bad"] == ["broken"] and "boom" in " ".join(res["errors"])


def test_report_after_the_dataset_moved_keeps_the_full_cards_and_says_so(card_run, tmp_path):
    """`vlmmpc report` on a run whose dataset is gone cannot draw the log, stop lines or frames:
    cards drawn with the scenes (newer than their results) stay as they were, one whose result
    changed since is drawn from the run's files, and the terminal says so."""
    import os

    run = tmp_path / "moved"
    shutil.copytree(card_run, run)
    man = json.loads((run / "manifest.json").read_text())
    man["config"]["scenes"]["dataroot"] = str(tmp_path / "gone")
    (run / "manifest.json").write_text(json.dumps(man))
    before = {p.name: p.read_bytes() for p in (run / "cards").glob("*.png")}
    stale = run / "results" / "scene-0553__mpc.json"
    os.utime(stale, (stale.stat().st_atime, (run / "cards" / "scene-0553__mpc.png").stat().st_mtime + 10))
    res = runner.invoke(app, ["report", str(run), "--scenes", "all"])
    assert res.exit_code == 0, res.output
    after = {p.name: p.read_bytes() for p in (run / "cards").glob("*.png")}
    assert set(after) == set(before)
    assert [n for n in after if after[n] != before[n]] == ["scene-0553__mpc.png"]
    text = " ".join(res.output.split())
    assert "could not be reloaded" in text and "5 cards drawn with the scenes before" in text
