"""``python -m carry_follower.tools.param_reference``: write
``docs/parameters.md``, the parameter reference, from the parameters' own
declarations.

Two sources, both found automatically, so a new parameter group or node
option needs only a re-run:

* every parameter group: each frozen dataclass deriving from the groups'
  base class (``carry_follower.params``) in any module of the package, with
  its fields' description, unit, range, choices and run-time flag (the
  metadata the core validates with and the ROS descriptors are built from);
* every node of ``carry_follower.nodes`` that can be built without
  arguments: it is constructed in a private ROS context (no spinning) and
  its declared parameters are read back with their descriptors, exactly as
  ``ros2 param describe`` would show them.  Parameters of a group are
  listed once, under the group, and the node names the groups it reads.

``--check`` writes nothing and exits 1 when the file on disk differs from
what would be written (the test suite runs it).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import math
import os
import pkgutil
import sys
import tempfile
from pathlib import Path

import carry_follower
from carry_follower import params as _params

DEFAULT_OUTPUT = Path(__file__).resolve().parents[2] / "docs" / "parameters.md"

#: Declared by rclpy for every node; not this package's.
_ROS_OWN = {"use_sim_time", "start_type_description_service"}


# -- discovery --------------------------------------------------------------

def _import_all(package, skip=("nodes",)) -> None:
    """Import every module of ``package`` so that every group is defined.
    The nodes are imported separately (they need rclpy)."""
    prefix = package.__name__ + "."
    for info in pkgutil.walk_packages(package.__path__, prefix):
        name = info.name
        if any(name.startswith(prefix + s) for s in skip):
            continue
        importlib.import_module(name)


def _subclasses(cls):
    out = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_subclasses(sub))
    return out


def parameter_groups():
    """Every parameter group class, in a stable order: those of
    :class:`carry_follower.params.Config` first, as it lists them, then the
    others by group name."""
    _import_all(carry_follower)
    found = {}
    for cls in _subclasses(_params._Group):
        if dataclasses.is_dataclass(cls) and cls.GROUP:
            found.setdefault(cls.GROUP, cls)
    order = list(_params.Config.GROUPS)
    names = [g for g in order if g in found] + sorted(
        g for g in found if g not in order)
    return [found[g] for g in names]


def node_classes():
    """``(module name, class)`` of every node class defined in
    ``carry_follower.nodes`` whose constructor needs no argument."""
    from rclpy.node import Node
    import carry_follower.nodes as nodes_pkg
    out = []
    for info in sorted(pkgutil.iter_modules(nodes_pkg.__path__),
                       key=lambda i: i.name):
        mod = importlib.import_module(f"{nodes_pkg.__name__}.{info.name}")
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ != mod.__name__ or not issubclass(cls, Node):
                continue
            required = [p for p in
                        inspect.signature(cls.__init__).parameters.values()
                        if p.name != "self" and p.default is p.empty
                        and p.kind in (p.POSITIONAL_OR_KEYWORD,
                                       p.KEYWORD_ONLY)]
            if not required:
                out.append((info.name, cls))
    return out


def node_parameters():
    """``{node name: [(name, value, descriptor), ...]}`` of every node of
    :func:`node_classes`, each built in a private context in a temporary
    working directory (a recorder opens its bag there)."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(args=["--ros-args", "--log-level", "warn"], context=ctx,
               domain_id=int(os.environ.get("ROS_DOMAIN_ID", "0")))
    out = {}
    cwd = os.getcwd()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            os.chdir(tmp)
            for _, cls in node_classes():
                node = cls(context=ctx)
                try:
                    names = sorted(n for n in node._parameters
                                   if n not in _ROS_OWN)
                    descs = node.describe_parameters(names)
                    out[node.get_name()] = [
                        (n, node.get_parameter(n).value, d)
                        for n, d in zip(names, descs)]
                finally:
                    close = getattr(node, "close", None)
                    if callable(close):
                        close()
                    node.destroy_node()
    finally:
        os.chdir(cwd)
        rclpy.try_shutdown(context=ctx)
    return out


# -- formatting -------------------------------------------------------------

def _num(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if v == math.pi:
            return "π"
        if v == math.pi / 2:
            return "π/2"
        return repr(v)
    return str(v)


def _value(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, str):
        return f"'{v}'"
    return _num(v)


def _bound(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def field_range(meta) -> str:
    """The rule of a field's metadata in interval notation."""
    if meta.get("choices") is not None:
        return ", ".join(f"`{c}`" for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    parts = []
    if lo is not None and hi is not None:
        parts.append(f"{'(' if meta.get('lo_open') else '['}{_bound(lo)}, "
                     f"{_bound(hi)}]")
    elif lo is not None:
        parts.append(f"{'>' if meta.get('lo_open') else '≥'} {_bound(lo)}")
    elif hi is not None:
        parts.append(f"≤ {_bound(hi)}")
    if meta.get("length") is not None:
        parts.append(f"{meta['length']} values")
    return "; ".join(parts)


def split_unit(description: str) -> tuple[str, str]:
    """A node option's description and its unit: the declarations write
    the unit last, in brackets ("... for this long [s]")."""
    import re
    m = re.match(r"^(.*?)\s*\[([^\[\]]+)\]$", description.strip())
    return (m.group(1), m.group(2)) if m else (description, "")


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _descriptor_range(d) -> str:
    if d.floating_point_range:
        r = d.floating_point_range[0]
        lo = "" if r.from_value <= -sys.float_info.max else _bound(r.from_value)
        hi = "" if r.to_value >= sys.float_info.max else _bound(r.to_value)
        if lo and hi:
            return f"[{lo}, {hi}]"
        return f"≥ {lo}" if lo else (f"≤ {hi}" if hi else "")
    if d.integer_range:
        r = d.integer_range[0]
        lo = "" if r.from_value <= -(2 ** 31 - 1) else str(r.from_value)
        hi = "" if r.to_value >= 2 ** 31 - 1 else str(r.to_value)
        if lo and hi:
            return f"[{lo}, {hi}]"
        return f"≥ {lo}" if lo else (f"≤ {hi}" if hi else "")
    return ""


def _group_section(cls, readers) -> list[str]:
    doc = " ".join((cls.__doc__ or "").split())
    lines = [f"### `{cls.GROUP}`", ""]
    if doc:
        lines += [doc, ""]
    where = f"`{cls.__module__}.{cls.__name__}`"
    read = ", ".join(f"`{n}`" for n in readers) or "no node (core only)"
    lines += [f"Class {where}; read by {read}.", "",
              "| parameter | default | unit | range | changes at run time "
              "| description |",
              "|---|---|---|---|---|---|"]
    defaults = cls()
    for f in dataclasses.fields(cls):
        meta = f.metadata
        lines.append(
            f"| `{cls.GROUP}.{f.name}` | {_cell(_value(getattr(defaults, f.name)))} "
            f"| {_cell(meta.get('unit', ''))} | {_cell(field_range(meta))} "
            f"| {'yes' if meta.get('runtime') else ''} "
            f"| {_cell(meta.get('description', ''))} |")
    return lines + [""]


def render(groups=None, nodes=None) -> str:
    """The text of ``docs/parameters.md``."""
    groups = parameter_groups() if groups is None else groups
    nodes = node_parameters() if nodes is None else nodes
    group_names = {g.GROUP for g in groups}
    readers = {g.GROUP: sorted(n for n, ps in nodes.items()
                               if any(p[0].partition(".")[0] == g.GROUP
                                      for p in ps))
               for g in groups}
    out = [
        "# Parameter reference",
        "",
        "<!-- Generated by `python -m carry_follower.tools.param_reference`"
        " from the parameter classes and the nodes' own declarations: do not"
        " edit by hand, re-run it. -->",
        "",
        "Written by `python -m carry_follower.tools.param_reference` from "
        "the parameters' own declarations; `--check` (run by the test suite)"
        " fails when this page is stale.  Every value here is a ROS "
        "parameter: set it in a `ros__parameters` file "
        "(`--ros-args --params-file FILE.yaml`, `run_scenario "
        "--params-file FILE.yaml`) or one by one (`-p "
        "controller.d_min:=0.45`).  [`config/carry_follower.yaml`]"
        "(../config/carry_follower.yaml) holds the shipped defaults (the "
        "same as below; a test holds them equal), "
        "[`config/paper_mode.yaml`](../config/paper_mode.yaml) on top of it "
        "gives the paper's method.  The core reads the same files "
        "(`carry_follower.params.load_config`).",
        "",
        "A bad value fails at start-up with a message naming the parameter, "
        "its value and the rule (exit code 2), e.g. `controller.d_min = 0.7 "
        "and controller.d_max = 0.6: d_min must be < d_max`.  Parameters "
        "marked *changes at run time* go through the node's set-parameters "
        "callback, which validates the new set as a whole; all others are "
        "read-only.",
        "",
        "## Parameter groups",
        "",
        "Each group is a frozen dataclass; the ROS parameter of a field is "
        "`<group>.<field>`.",
        "",
    ]
    for g in groups:
        out += _group_section(g, readers[g.GROUP])
    out += [
        "## Node options",
        "",
        "The options each node declares besides its groups, with their "
        "declared defaults, ranges and descriptions.",
        "",
    ]
    for name in sorted(nodes):
        params = nodes[name]
        own = [p for p in params if p[0].partition(".")[0] not in group_names]
        used = sorted({p[0].partition(".")[0] for p in params
                       if p[0].partition(".")[0] in group_names})
        out += [f"### `{name}`", ""]
        if used:
            out += ["Groups: " + ", ".join(f"`{g}`" for g in used) + ".", ""]
        if own:
            out += ["| parameter | default | unit | range "
                    "| changes at run time | description |",
                    "|---|---|---|---|---|---|"]
            for n, value, d in own:
                text, unit = split_unit(d.description)
                out.append(
                    f"| `{n}` | {_cell(_value(value))} | {_cell(unit)} "
                    f"| {_cell(_descriptor_range(d))} "
                    f"| {'' if d.read_only else 'yes'} "
                    f"| {_cell(text)} |")
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.tools.param_reference",
        description="Write the parameter reference (docs/parameters.md) "
                    "from the parameter classes and the nodes' declarations.")
    ap.add_argument("--output", type=Path, default=DEFAULT_OUTPUT,
                    help="file to write (default: %(default)s)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if the file is stale")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        current = args.output.read_text() if args.output.is_file() else ""
        if current != text:
            print(f"{args.output} is stale: run python -m "
                  f"carry_follower.tools.param_reference", file=sys.stderr)
            return 1
        print(f"{args.output} is up to date")
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
