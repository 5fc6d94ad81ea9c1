"""The one loader of pre-trained weights: read a file, plan through `checkpoints.weights.plan_transfer`, report,
refuse or apply, by a policy.

Every load of pre-trained weights goes through `load_pretrained`: tools/train.py --pretrained_model (report), a
detector fine-tuned through OpenPCDet (strict, or report with MODEL.PRETRAINED_STRICT: False) and the probe's
encoder (encoder-only). A resume is not a pre-trained load: `checkpoints.files.load_model_state`.
"""
import logging
import os
from dataclasses import dataclass, field

from ..checkpoints.files import read_weights
from ..checkpoints.weights import apply_plan, plan_transfer, spconv_weight_keys, top_module, unwrap_model
from .encoder import BACKBONE_PREFIX, ENCODER_PREFIXES, PretrainedLoadError, encoder_prefixes_of, mismatch_hints

_LOG = logging.getLogger(__name__)
POLICIES = ("strict", "report", "encoder-only")


@dataclass
class LoadReport:
    loaded: list = field(default_factory=list)
    missing: list = field(default_factory=list)
    mismatched: list = field(default_factory=list)  # (key, expected_shape, found_shape)
    unexpected: list = field(default_factory=list)
    per_prefix: dict = field(default_factory=dict)  # prefix -> (loaded, total), of the policy's prefixes


def _describe(entry):
    return "absent" if entry.status == "missing" else entry.found


def _log_plan(plan, prefixes, logger):
    """Per module loaded/total (the modules outside `prefixes` first), each spconv 1.x conversion, each weight not
    updated and the checkpoint keys the model lacks."""
    for prefix, (done, total) in plan.per_prefix().items():
        if prefix not in prefixes:
            logger.info("%s: %d/%d", prefix, done, total)
    for entry in plan.with_status("convert"):
        logger.info("Converted %s from %s to %s (%s)", entry.key, entry.found, entry.expected, entry.note)
    for prefix, counts in plan.per_prefix(prefixes).items():
        (logger.info if counts[1] else logger.warning)("%s: %d/%d", prefix, *counts)
    for entry in plan.not_updated():
        logger.info("Not updated weight %s: expected shape %s, found %s", entry.key, entry.expected, _describe(entry))
    if plan.unexpected:
        logger.info("Ignored %d checkpoint keys not in the model: %s",
                    len(plan.unexpected), ", ".join(k for k, _ in plan.unexpected))


def _strict_error(plan, not_updated, target, source, filename):
    lines = [f"pre-trained weights do not fit this model: {len(not_updated)} weights not updated from "
             f"{os.fspath(filename)}:"]
    lines += [f"  {e.key}: expected shape {e.expected}, found {_describe(e)}" for e in not_updated]
    lines += [f"  hint: {h}" for h in mismatch_hints(plan, target, source)]
    lines.append("  (set MODEL.PRETRAINED_STRICT: False to load the weights that match anyway)")
    return PretrainedLoadError("\n".join(lines))


def _encoder_only_error(plan, filename):
    missing = [e.key for e in plan.with_status("missing", prefixes=(BACKBONE_PREFIX,))]
    mismatched = plan.with_status("mismatch")
    if not missing and not mismatched:
        return None
    lines = [f"  {k}: absent" for k in missing[:5]]
    lines += [f"  {e.key}: model {e.expected}, checkpoint {e.found}" for e in mismatched[:5]]
    return PretrainedLoadError(f"{os.fspath(filename)}: {len(missing)} encoder weights missing and "
                               f"{len(mismatched)} of another shape; the checkpoint does not fit the model's "
                               "encoder:\n" + "\n".join(lines))


def load_pretrained(model, filename, policy="strict", prefixes=ENCODER_PREFIXES, logger=None):
    """Load the weights of `filename` (a checkpoint's model_state or a bare state dict) into `model` in memory,
    by exact name and shape (spconv 1.x weights converted, as OpenPCDet does); returns a LoadReport.

    `prefixes` are the top-level modules the policy is about (None: every module of the model):
    - strict: load every weight that fits; refuse (PretrainedLoadError, before changing the model, naming each
      weight with its expected and found shape, and a hint) when one under `prefixes` would not be updated;
    - report: load every weight that fits, warn how many under `prefixes` keep their initial values;
    - encoder-only: load only the weights under `prefixes`; refuse when one has another shape or a backbone_3d
      weight is absent (a parameter-free VFE or map-to-BEV has none to load).
    Logs the file and its version, loaded/total per module, each conversion and weight not updated, the
    checkpoint keys the model lacks, then `==> Done (loaded n/N)`.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy {policy!r}: one of {POLICIES}")
    logger = logger or _LOG
    model = unwrap_model(model)
    source, version = read_weights(filename)
    target = model.state_dict()
    if policy == "encoder-only":
        target = {k: v for k, v in target.items() if top_module(k) in prefixes}
    plan = plan_transfer(target, source, spconv_weight_keys(model))
    prefixes = list(plan.per_prefix()) if prefixes is None else encoder_prefixes_of(target, prefixes)
    logger.info("==> Loading pre-trained weights from %s (version: %s)", os.fspath(filename), version)
    _log_plan(plan, prefixes, logger)
    not_updated = plan.not_updated(prefixes)
    if policy == "encoder-only":
        error = _encoder_only_error(plan, filename)
        if error is not None:
            raise error
    elif policy == "strict" and not_updated:
        raise _strict_error(plan, not_updated, target, source, filename)
    apply_plan(model, plan, source)
    logger.info("==> Done (loaded %d/%d)", sum(e.updated for e in plan.entries), len(plan.entries))
    if policy == "report" and not_updated:
        logger.warning("%d weights of %s keep their initial values", len(not_updated), ", ".join(prefixes))
    return LoadReport(loaded=[e.key for e in plan.entries if e.updated],
                      missing=[e.key for e in plan.with_status("missing")],
                      mismatched=[(e.key, e.expected, e.found) for e in plan.with_status("mismatch")],
                      unexpected=[k for k, _ in plan.unexpected], per_prefix=dict(plan.per_prefix(prefixes)))
