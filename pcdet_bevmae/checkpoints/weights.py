"""The one way the weights of a state dict are matched to a model and loaded into it, in memory.

`plan_transfer` says, for every weight of a model, whether a state dict updates it (same name and shape, or a
spconv 1.x layout that converts) and why not otherwise; `apply_plan` loads a plan. Every load goes through them:
`checkpoint.load_model_state` (resume), `transfer.load_pretrained` (every load of pre-trained weights) and
`transfer.check_transfer` (a report, no load).
"""
from collections import OrderedDict
from dataclasses import dataclass, field

import torch
from torch import nn

SPCONV1_TO_NATIVE = "spconv 1.x [kD,kH,kW,in,out] -> [kD,kH,kW,out,in]"
SPCONV1_TO_KRSC = "spconv 1.x [kD,kH,kW,in,out] -> KRSC [out,kD,kH,kW,in]"


def unwrap_model(model):
    if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
        return model.module
    return model


def top_module(key):
    return key.split(".", 1)[0]


def shape_of(value):
    return tuple(value.shape) if hasattr(value, "shape") else None


def spconv_weight_keys(model):
    """State-dict keys of the weights of every spconv convolution in `model`."""
    try:
        from spconv.pytorch.conv import SparseConvolution
    except ImportError:  # pragma: no cover - spconv is a dependency
        return set()
    return {(f"{name}.weight" if name else "weight") for name, module in unwrap_model(model).named_modules()
            if isinstance(module, SparseConvolution)}


def convert_spconv1(value, expected_shape):
    """A spconv 1.x weight [kD,kH,kW,in,out] in the model's layout, as OpenPCDet's loader converts it.

    Returns (tensor, description), or None when neither conversion gives `expected_shape`.
    """
    if not isinstance(value, torch.Tensor) or value.dim() != 5:
        return None
    native = value.transpose(-1, -2)
    if tuple(native.shape) == tuple(expected_shape):
        return native.contiguous(), SPCONV1_TO_NATIVE
    krsc = value.permute(4, 0, 1, 2, 3)
    if tuple(krsc.shape) == tuple(expected_shape):
        return krsc.contiguous(), SPCONV1_TO_KRSC
    return None


@dataclass
class KeyPlan:
    key: str
    status: str  # load | convert | mismatch | missing
    expected: tuple
    found: tuple = None
    note: str = ""

    @property
    def updated(self):
        return self.status in ("load", "convert")


@dataclass
class TransferPlan:
    entries: list = field(default_factory=list)       # one KeyPlan per model key, in model order
    unexpected: list = field(default_factory=list)    # (key, shape) of checkpoint keys the model lacks
    converted: dict = field(default_factory=dict)     # key -> tensor in the model's layout

    def with_status(self, *statuses, prefixes=None):
        return [e for e in self.entries if e.status in statuses
                and (prefixes is None or top_module(e.key) in prefixes)]

    def not_updated(self, prefixes=None):
        return self.with_status("mismatch", "missing", prefixes=prefixes)

    def per_prefix(self, prefixes=None):
        """prefix -> (updated, total), for the given prefixes or all of the model's, in model order."""
        order = list(prefixes) if prefixes is not None else list(dict.fromkeys(top_module(e.key)
                                                                                for e in self.entries))
        counts = OrderedDict((p, [0, 0]) for p in order)
        for e in self.entries:
            p = top_module(e.key)
            if p in counts:
                counts[p][1] += 1
                counts[p][0] += e.updated
        return OrderedDict((p, tuple(v)) for p, v in counts.items())


def plan_transfer(target_state, source_state, spconv_keys=()):
    """What loading `source_state` into a model with `target_state` would do, key by key."""
    plan = TransferPlan(unexpected=[(k, shape_of(v)) for k, v in source_state.items() if k not in target_state])
    for key, value in target_state.items():
        expected = shape_of(value)
        if key not in source_state:
            plan.entries.append(KeyPlan(key, "missing", expected))
            continue
        found = shape_of(source_state[key])
        if found == expected:
            plan.entries.append(KeyPlan(key, "load", expected, found))
            continue
        converted = convert_spconv1(source_state[key], expected) if key in spconv_keys else None
        if converted is not None:
            plan.converted[key] = converted[0]
            plan.entries.append(KeyPlan(key, "convert", expected, found, converted[1]))
        else:
            plan.entries.append(KeyPlan(key, "mismatch", expected, found))
    return plan


def apply_plan(model, plan, source, everything=False, strict=False):
    """Load `plan` into `model` in memory: the tensors it updates, spconv 1.x ones converted. With `everything`,
    every key of `source` goes to torch's load_state_dict (`strict` then refuses a missing or unexpected key, and
    torch always refuses a misshapen one), as a resume wants. Returns torch's (missing_keys, unexpected_keys)."""
    model = unwrap_model(model)
    if not everything:
        values = {e.key: plan.converted.get(e.key, source[e.key]) for e in plan.entries if e.updated}
        return model.load_state_dict(values, strict=False)
    values = source
    if plan.converted:
        values = OrderedDict((k, plan.converted.get(k, v)) for k, v in source.items())
        if hasattr(source, "_metadata"):  # per-module versions, which load_state_dict reads
            values._metadata = source._metadata
    return model.load_state_dict(values, strict=strict)
