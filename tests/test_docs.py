"""The documentation cannot drift: generated parameter page, shipped YAML, links, README size.

- docs/parameters.md is exactly what tools/gen_param_docs.py generates from the nodes' Spec
  tables and flexobs_core.estimation.config.EstimatorConfig (a new parameter fails here until the
  page is regenerated; the message says the command).
- every Spec parameter is a key of its node's shipped YAML, with a comment above it, and every
  key is a Spec parameter.
- every relative link and image in README.md and docs/*.md points at an existing file.
- README.md stays a front page: <= 12 KB, the two commands, a link to every docs/ page.
- the headline benchmark figures of README.md and docs/performance.md are those of
  bench/results/*.json (a re-run benchmark must be re-quoted).
"""
from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"

# Pages other engineers are writing in the same session (issues 17, 19, 20, 21). README links
# them already; until each is committed its links are skipped by name, only while it is absent.
PAGES_IN_PROGRESS = {"campaigns.md", "tuning.md", "geometric_stiffness.md",
                     "sensor_profiles.md", "fusion.md"}

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _gen():
    spec = importlib.util.spec_from_file_location("gen_param_docs", ROOT / "tools" / "gen_param_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def gen():
    mod = _gen()
    return mod, mod.collect()


def test_parameter_page_is_the_generated_one(gen):
    mod, nodes = gen
    want = mod.render(nodes)
    have = mod.OUT.read_text() if mod.OUT.exists() else ""
    if have != want:
        old, new = have.splitlines(), want.splitlines()
        i = next((k for k, (x, y) in enumerate(zip(old, new, strict=False)) if x != y), min(len(old), len(new)))
        first = (f"first difference at line {i + 1}:\n  page:      {old[i] if i < len(old) else '<end>'}"
                 f"\n  generated: {new[i] if i < len(new) else '<end>'}")
        pytest.fail(f"docs/parameters.md is out of date with the Spec tables / EstimatorConfig: run\n"
                    f"    {mod.COMMAND}\nand commit docs/parameters.md ({first})", pytrace=False)


def test_every_node_parameter_is_in_its_shipped_yaml_with_a_comment(gen):
    mod, nodes = gen
    assert {n["node"] for n in nodes} >= {"flexobs_plant", "flexobs_estimator",
                                          "flexobs_controller", "flexobs_markers"}
    problems = mod.yaml_problems(nodes)
    assert not problems, "\n".join(problems)


def test_config_comments_are_read(gen):
    """The EstimatorConfig table carries the dataclass comments (the parser did not break)."""
    mod, nodes = gen
    est = next(n for n in nodes if n["node"] == "flexobs_estimator")
    rows = {r[0]: r for r in mod.estimator_config_rows(est["specs"])}
    assert "re-initialise" in rows["max_rejections"][3]
    assert rows["gate"][2] and "six-bar" in rows["gate"][3]


def _pages():
    return [README] + sorted(DOCS.glob("*.md"))


def _links(page: Path):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)   # not inside code blocks
    for target in LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue                                                  # http(s), mailto, anchors
        yield target.split("#", 1)[0]


@pytest.mark.parametrize("page", _pages(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_point_at_files(page):
    missing = []
    for target in _links(page):
        path = (page.parent / target).resolve()
        if path.exists():
            continue
        if path.parent == DOCS and path.name in PAGES_IN_PROGRESS:
            continue                                                  # being written (see above)
        missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)}: links to missing files: {missing}"


def test_readme_is_a_front_page():
    text = README.read_text()
    size = len(text.encode())
    assert size <= 12 * 1024, f"README.md is {size} bytes; the limit is 12 KB (move detail to docs/)"
    assert "./flexobs demo" in text and "./flexobs test" in text
    linked = {Path(t).name for t in _links(README) if t.startswith("docs/")}
    pages = {p.name for p in DOCS.glob("*.md")} | PAGES_IN_PROGRESS
    assert pages <= linked, f"README.md does not link {sorted(pages - linked)}"


def _thousands(v) -> str:
    return f"{int(v):,}".replace(",", " ")


# Headline figures: (results file, key path, {page: format}); a benchmark re-run that changes a
# figure fails here until the pages quote the new number (with the load it ran at).
FIGURES = [
    ("ekf.json", "reduced.step_ms.median", {"README.md": "{:.2f} ms", "docs/performance.md": "{:.3f} ms"}),
    ("ekf.json", "reduced_python.step_ms.median", {"README.md": "{:.2f} ms", "docs/performance.md": "{:.3f} ms"}),
    ("ekf.json", "full.step_ms.median", {"README.md": "{:.2f} ms", "docs/performance.md": "{:.3f} ms"}),
    ("ros.json", "samples_published", {"README.md": _thousands, "docs/performance.md": _thousands}),
    ("ros.json", "latency_ms.median", {"README.md": "{:.2f} ms", "docs/performance.md": "{:.2f} ms"}),
    ("ros.json", "latency_ms.p99", {"README.md": "{:.1f} ms", "docs/performance.md": "{:.2f} ms"}),
    ("soak.json", "samples_estimated", {"README.md": _thousands, "docs/performance.md": _thousands}),
    ("bags.json", "reestimate.speed_x_realtime", {"README.md": "{:.1f}×", "docs/performance.md": "{:.1f}×"}),
]


@pytest.mark.parametrize("results, key, pages", FIGURES, ids=[f"{r}:{k}" for r, k, _ in FIGURES])
def test_headline_figures_are_the_benchmarks_results(results, key, pages):
    import json
    value = json.loads((ROOT / "bench" / "results" / results).read_text())
    for part in key.split("."):
        value = value[part]
    for page, fmt in pages.items():
        want = fmt(value) if callable(fmt) else fmt.format(value)
        assert want in (ROOT / page).read_text(), (
            f"{page} does not quote bench/results/{results} {key} = {value!r} as '{want}': the "
            f"benchmark was re-run; update the figure (and the load it ran at) in {page}")
