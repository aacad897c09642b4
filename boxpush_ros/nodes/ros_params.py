"""Model parameters as ROS 2 parameters: declared with descriptors and ranges, checked.

Every ``ModelParams`` field becomes a parameter of the same name (contact points
as 'x,y;x,y;x,y' strings), so ``config/paper.yaml`` and ``-p name:=value`` set them.
"""

from __future__ import annotations

import dataclasses
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from ..core.params import ModelParams, _tuple_to_str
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


def declare_model_parameters(node) -> None:
    defaults = ModelParams()
    for f in dataclasses.fields(ModelParams):
        m, value = f.metadata, getattr(defaults, f.name)
        if isinstance(value, tuple):
            value = _tuple_to_str(value)
        doc = f"{m['doc']} ({m['origin']})"
        node.declare_parameter(f.name, value, descriptor(doc, m["lo"], m["hi"],
                                                         integer=isinstance(value, int)
                                                         and not isinstance(value, bool)))


def model_params_from_node(node) -> ModelParams:
    """ModelParams from the node's parameters; ValueError naming a bad one."""
    overrides = {}
    for f in dataclasses.fields(ModelParams):
        overrides[f.name] = node.get_parameter(f.name).value
    return ModelParams().with_overrides(overrides)


def choice_parameter(node, name: str, choices) -> str:
    """A declared string parameter that must be one of ``choices``."""
    value = node.get_parameter(name).value
    if value not in choices:
        raise ValueError(f"parameter '{name}' = '{value}' is not one of {', '.join(choices)}")
    return value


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


def declare_team_parameters(node, seed_doc: str) -> str:
    """``algorithm``, ``seed`` and every model parameter; returns the checked algorithm."""
    from ..core.params import ALGORITHMS
    node.declare_parameter("algorithm", "single", descriptor(
        f"algorithm of the team: {', '.join(ALGORITHMS)}"))
    node.declare_parameter("seed", 0, descriptor(seed_doc, 0, SEED_MAX, integer=True))
    declare_model_parameters(node)
    return choice_parameter(node, "algorithm", ALGORITHMS)
