"""Generate docs/parameters.md from the one parameter definition, and check the shipped YAML.

The parameters of every node are the ``Spec`` tables of the node modules (``flexobs_ros.params
.Spec``: name, default, description, range, choices); the estimator's filter settings are the
fields of ``flexobs_core.estimation.config.EstimatorConfig`` (``config_fields()``), most of them also
estimator parameters of the same name.  This script finds every module under ``src/`` that
builds ``Spec(...)`` entries, imports it, and writes one table per node, then one table of the
``EstimatorConfig`` fields (with their source comments) saying which are ROS parameters.

It also checks each node's shipped parameter file (``src/*/config/<node>.yaml`` for the node
``flexobs_<node>``): every Spec parameter is a key under ``/**: ros__parameters``, every key is
a Spec parameter, and every key has a comment line right above it.

Run inside the environment (it imports rclpy through the nodes):

    ./flexobs exec python tools/gen_param_docs.py           # write docs/parameters.md
    ./flexobs exec python tools/gen_param_docs.py --check   # exit 1 if stale or YAML out of sync

``tests/test_docs.py`` runs the check, so a new Spec entry or config field without a
regenerated page (or without its YAML line) fails the suite with this command in the message.
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
from dataclasses import fields
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "parameters.md"
COMMAND = "./flexobs exec python tools/gen_param_docs.py"


# --------------------------------------------------------------------------- discovery

def spec_modules(root: Path = ROOT) -> list[tuple[str, Path]]:
    """(module name, file) of every non-test module under src/ that builds Spec(...) entries."""
    found = []
    for f in sorted((root / "src").glob("*/*/**/*.py")):
        rel = f.relative_to(root / "src")
        pkg_root = rel.parts[0]
        if "test" in rel.parts or f.name == "params.py" or rel.parts[1] != pkg_root:
            continue
        text = f.read_text()
        if not (re.search(r"\bSpec\(", text) and "flexobs_ros.params" in text):
            continue                                    # Spec of flexobs_ros.params only
        found.append((".".join(rel.parts[1:-1] + (f.stem,)), f))
    return found


def node_specs(module):
    """The node's Spec tuple: ``PARAMS``, else the result of a ``*specs*()`` function."""
    from flexobs_ros.params import Spec
    if isinstance(getattr(module, "PARAMS", None), tuple):
        return tuple(module.PARAMS)
    for name in sorted(dir(module)):
        obj = getattr(module, name)
        if "specs" in name.lower() and callable(obj):
            specs = tuple(obj())
            if specs and all(isinstance(s, Spec) for s in specs):
                return specs
    raise SystemExit(f"gen_param_docs: {module.__name__} builds Spec(...) entries but has no "
                     "PARAMS tuple or *specs*() function: tell tools/gen_param_docs.py where they are")


def node_name(source: str, module_name: str) -> str:
    m = re.search(r'super\(\)\.__init__\(\s*"([^"]+)"', source)
    return m.group(1) if m else module_name.rsplit(".", 1)[-1]


def shipped_yaml(node: str, root: Path = ROOT) -> Path | None:
    """src/*/config/<x>.yaml for the node flexobs_<x> (markers.yaml for flexobs_markers)."""
    stem = node.removeprefix("flexobs_")
    hits = sorted((root / "src").glob(f"*/config/{stem}.yaml"))
    return hits[0] if hits else None


def collect(root: Path = ROOT) -> list[dict]:
    nodes = []
    for modname, f in spec_modules(root):
        mod = importlib.import_module(modname)
        name = node_name(f.read_text(), modname)
        nodes.append({"node": name, "module": modname, "file": f.relative_to(root).as_posix(),
                      "specs": node_specs(mod), "yaml": shipped_yaml(name, root)})
    order = {"flexobs_plant": 0, "flexobs_estimator": 1, "flexobs_controller": 2, "flexobs_markers": 3}
    return sorted(nodes, key=lambda n: (order.get(n["node"], 99), n["node"]))


# --------------------------------------------------------------------------- EstimatorConfig

def config_comments(cls) -> dict[str, str]:
    """Field name -> the comment on its line and the aligned comment lines below it."""
    import inspect
    lines = inspect.getsource(cls).splitlines()
    out: dict[str, str] = {}
    current = None
    for line in lines:
        m = re.match(r"\s+(\w+)\s*:\s*[^=#]+=.*?#\s?(.*)$", line)
        if m and not line.lstrip().startswith("#"):
            current = m.group(1)
            out[current] = m.group(2).strip()
            continue
        m2 = re.match(r"\s+#\s{8,}(.*)$", line)       # continuation: '#' then deep alignment
        if m2 and current:
            out[current] += " " + m2.group(1).strip()
            continue
        if re.match(r"\s+\w+\s*:", line) and not line.lstrip().startswith("#"):
            current = None                              # a field without a comment
            continue
        current = None if not line.strip().startswith("#") else current
    return out


def estimator_config_rows(estimator_specs) -> list[tuple]:
    from flexobs_core.estimation.config import EstimatorConfig, config_fields
    defaults = config_fields()
    comments = config_comments(EstimatorConfig)
    ros = {s.name for s in estimator_specs}
    rows = []
    for f in fields(EstimatorConfig):
        rows.append((f.name, defaults[f.name], f.name in ros, comments.get(f.name, "")))
    return rows


# --------------------------------------------------------------------------- rendering

def fmt_value(v) -> str:
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, list):
        return "`[" + ", ".join(fmt_value(x).strip("`") for x in v) + "]`"
    return f"`{v!r}`"


def fmt_type(v) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, list):
        return "float[]" if all(isinstance(x, float) for x in v) else "list"
    return type(v).__name__


def fmt_range(s) -> str:
    if s.choices:
        return " \\| ".join(f"`{c}`" for c in s.choices)
    if s.lo is None and s.hi is None:
        return ""
    def num(v):
        return str(int(v)) if isinstance(s.default, int) else f"{v:g}"
    lo = "-inf" if s.lo is None else num(s.lo)
    hi = "inf" if s.hi is None else num(s.hi)
    return f"[{lo}, {hi}]"


def cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def render(nodes: list[dict]) -> str:
    w = []
    w.append("# Parameter reference\n")
    w.append("<!-- GENERATED by tools/gen_param_docs.py from the nodes' Spec tables and "
             "flexobs_core.estimation.config.EstimatorConfig. Do not edit: run\n     "
             f"{COMMAND}\n-->\n")
    w.append("Every node parameter is declared read-only with a ParameterDescriptor (description, "
             "range, choices) and validated at start (`flexobs_ros.params.declare_all`): a bad "
             "value stops the node with `invalid parameter 'NAME': ...`, exit 2. The shipped "
             "parameter files carry the same description as a comment above each key (keys "
             "under `/**`, so any node name matches). Topics, QoS and frames: [ros.md](ros.md).\n")
    w.append("| node | module | shipped parameter file | parameters |\n| --- | --- | --- | --- |")
    for n in nodes:
        y = n["yaml"].relative_to(ROOT).as_posix() if n["yaml"] else "(none)"
        w.append(f"| `{n['node']}` | `{n['module']}` | `{y}` | {len(n['specs'])} |")
    w.append("")
    for n in nodes:
        w.append(f"## `{n['node']}`\n")
        y = n["yaml"].relative_to(ROOT).as_posix() if n["yaml"] else None
        w.append(f"Declared in `{n['file']}`" + (f"; shipped values in `{y}`." if y else ".") + "\n")
        w.append("| parameter | type | default | range / choices | description |")
        w.append("| --- | --- | --- | --- | --- |")
        for s in n["specs"]:
            w.append(f"| `{s.name}` | {fmt_type(s.default)} | {fmt_value(s.default)} | "
                     f"{fmt_range(s)} | {cell(s.description)} |")
        w.append("")
    est = next((n for n in nodes if n["node"] == "flexobs_estimator"), None)
    if est is not None:
        rows = estimator_config_rows(est["specs"])
        w.append("## `EstimatorConfig` (flexobs_core.estimation.config)\n")
        w.append("The ROS-free estimator core (`EstimatorCore`, used by the estimator node, "
                 "`./flexobs reestimate` and the offline studies) takes these fields "
                 "(`config_fields()` gives the defaults). Fields marked *yes* are estimator node "
                 "parameters of the same name (description above); the others are set only "
                 "from Python (`EstimatorConfig(...)`, `EstimatorConfig.from_dict`). Comments "
                 "are those of the dataclass source.\n")
        w.append("| field | default | node parameter | comment in the source |")
        w.append("| --- | --- | --- | --- |")
        for name, default, ros, comment in rows:
            w.append(f"| `{name}` | {fmt_value(default)} | {'yes' if ros else 'no'} | {cell(comment)} |")
        w.append("")
    return "\n".join(w)


# --------------------------------------------------------------------------- YAML check

def yaml_problems(nodes: list[dict]) -> list[str]:
    """Spec <-> shipped YAML: same keys, every key with a comment above it."""
    import yaml
    problems = []
    for n in nodes:
        if n["yaml"] is None:
            problems.append(f"{n['node']}: no shipped parameter file src/*/config/"
                            f"{n['node'].removeprefix('flexobs_')}.yaml")
            continue
        rel = n["yaml"].relative_to(ROOT).as_posix()
        text = n["yaml"].read_text()
        keys = (yaml.safe_load(text) or {}).get("/**", {}).get("ros__parameters", {}) or {}
        names = [s.name for s in n["specs"]]
        for name in names:
            if name not in keys:
                problems.append(f"{rel}: parameter '{name}' of {n['node']} (Spec in {n['file']}) "
                                "is missing: add it with its description as a comment")
        for k in keys:
            if k not in names:
                problems.append(f"{rel}: key '{k}' is not a parameter of {n['node']} ({n['file']})")
        lines = text.splitlines()
        for i, line in enumerate(lines):
            m = re.match(r"^ {4}(\w+)\s*:", line)
            if not m or m.group(1) not in keys:
                continue
            j = i - 1
            while j >= 0 and not lines[j].strip():
                j -= 1
            if j < 0 or not lines[j].lstrip().startswith("#"):
                problems.append(f"{rel}: key '{m.group(1)}' has no comment line above it")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="do not write: exit 1 if docs/parameters.md is stale or a YAML is out of sync")
    ap.add_argument("-o", "--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    nodes = collect()
    text = render(nodes)
    problems = yaml_problems(nodes)
    if a.check:
        if not a.out.exists() or a.out.read_text() != text:
            problems.insert(0, f"{a.out.relative_to(ROOT)} is stale: run {COMMAND}")
        for p in problems:
            print(f"gen_param_docs: {p}", file=sys.stderr)
        return 1 if problems else 0
    a.out.write_text(text)
    print(f"wrote {a.out.relative_to(ROOT)}: {sum(len(n['specs']) for n in nodes)} parameters "
          f"of {len(nodes)} nodes")
    for p in problems:
        print(f"gen_param_docs: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.path[:0] = [str(p) for p in sorted((ROOT / "src").glob("*")) if p.is_dir()]
    sys.exit(main())
