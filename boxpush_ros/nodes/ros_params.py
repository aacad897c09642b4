"""Node parameters as data: declared with descriptors and ranges, read once, listed by --help.

Each node lists its parameters as :class:`NodeParam` entries; ``read_config`` declares
them all and reads them into the node's frozen config dataclass in one go, and
``parameters_help`` prints the same list (name, type, default, range, description)
for ``--help`` without starting ROS.  Every ``ModelParams`` field becomes a parameter
of the same name (contact points as 'x,y;x,y;x,y' strings), so ``config/paper.yaml``
and ``-p name:=value`` set them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from ..core.params import ALGORITHMS, ModelParams, _tuple_to_str
from ..core.trials import SEED_MAX


def descriptor(doc: str, lo=None, hi=None, integer=False, read_only=True) -> ParameterDescriptor:
    d = ParameterDescriptor(description=doc, read_only=read_only)
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                         step=0.0)]
    return d


@dataclass(frozen=True)
class NodeParam:
    """One ROS parameter of a node: its default (which fixes its type), what it means,
    and the allowed range or choices."""
    name: str
    default: object
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple | None = None
    lo_open: bool = False
    hi_open: bool = False
    removed: tuple = ()   # (value, why) of levels that no longer exist

    @property
    def integer(self) -> bool:
        return isinstance(self.default, int) and not isinstance(self.default, bool)

    def descriptor(self) -> ParameterDescriptor:
        return descriptor(self.doc, self.lo, self.hi, integer=self.integer)

    def check(self, value):
        for old, why in self.removed:
            if value == old:
                raise ValueError(f"parameter '{self.name}' = '{value}' was removed: {why}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"parameter '{self.name}' = '{value}' is not one of "
                             f"{', '.join(self.choices)}")
        return value

    def help_line(self) -> str:
        kind = {bool: "bool", int: "int", float: "float", str: "string"}.get(
            type(self.default), "string array")
        limits = ""
        if self.choices is not None:
            limits = f"; one of {', '.join(self.choices)}"
        elif self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else _number(self.lo)
            hi = "inf" if self.hi is None else _number(self.hi)
            limits = (f"; range {'(' if self.lo_open or self.lo is None else '['}{lo}, "
                      f"{hi}{')' if self.hi_open or self.hi is None else ']'}")
        default = self.default
        if isinstance(default, bool):
            default = "true" if default else "false"
        elif isinstance(default, str):
            default = repr(default)
        elif isinstance(default, float):
            default = _number(default)
        return f"{self.name} ({kind}, default {default}{limits}): {self.doc}"


def _number(v) -> str:
    if isinstance(v, int) or (math.isfinite(v) and v == int(v) and abs(v) < 1e15):
        return str(int(v))
    return ("inf" if v > 0 else "-inf") if math.isinf(v) else f"{v:g}"


def model_parameters() -> tuple:
    """One NodeParam per ModelParams field (docs carry the origin: paper / our choice)."""
    defaults = ModelParams()
    out = []
    for f in dataclasses.fields(ModelParams):
        m, value = f.metadata, getattr(defaults, f.name)
        if isinstance(value, tuple):
            value = _tuple_to_str(value)
        out.append(NodeParam(f.name, value, f"{m['doc']} ({m['origin']})", m["lo"], m["hi"],
                             m["choices"], m["lo_open"], m["hi_open"]))
    return tuple(out)


def team_parameters(seed_doc: str) -> tuple:
    """``algorithm``, ``seed``, ``team_key_file`` and every model parameter (world_sim
    and learner, trial-batched or not)."""
    return (NodeParam("algorithm", "single", "algorithm of the team", choices=ALGORITHMS),
            NodeParam("seed", 0, seed_doc, 0, SEED_MAX),
            NodeParam("team_key_file", "", "file holding the team key: every lockstep message "
                      "is signed with it and messages without its MAC are dropped (forged); "
                      "'' = the file named by BOXPUSH_TEAM_KEY_FILE, else no key "
                      "(msg_docs/recovery.md)")) + model_parameters()


def read_team_key(node):
    """The node's team key (bytes; team/integrity.py) or None; ValueError (one line)
    for a missing or bad key file."""
    from ..team.integrity import KEY_PARAMETER, key_from
    return key_from(node.get_parameter(KEY_PARAMETER).value)


def read_config(node, config_class, params):
    """Declare ``params`` on ``node``, read them once, and build ``config_class`` (a
    dataclass whose fields are parameter names, plus ``params``: the ModelParams when
    the node takes the model parameters).  ValueError names a bad parameter."""
    model = {f.name for f in dataclasses.fields(ModelParams)}
    values = {}
    for p in params:
        node.declare_parameter(p.name, p.default, p.descriptor())
        value = node.get_parameter(p.name).value
        values[p.name] = value if p.name in model else p.check(value)  # ModelParams checks its own
    kwargs = {f.name: values[f.name] for f in dataclasses.fields(config_class)
              if f.name != "params"}
    if "params" in {f.name for f in dataclasses.fields(config_class)}:
        kwargs["params"] = ModelParams().with_overrides(
            {k: v for k, v in values.items() if k in model})
    return config_class(**kwargs)


def output_file_parameter(node, name: str) -> str:
    """A declared string parameter naming a file this node writes ('' = none): its folder
    must exist and be writable, and the path must not be a folder (checked at start,
    not at the first save)."""
    import os
    path = node.get_parameter(name).value
    if not path:
        return path
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise ValueError(f"parameter '{name}' = '{path}' is a folder, not a file")
    if not os.path.isdir(folder):
        raise ValueError(f"parameter '{name}' = '{path}': folder '{folder}' does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"parameter '{name}' = '{path}': folder '{folder}' is not writable")
    return path


def parameters_help(params) -> str:
    """The --help text of a node's parameters, one per line."""
    lines = ["parameters (--ros-args -p name:=value, or --ros-args --params-file FILE):"]
    lines += [f"  {p.help_line()}" for p in params]
    return "\n".join(lines)
