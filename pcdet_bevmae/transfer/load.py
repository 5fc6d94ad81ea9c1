"""The loader behind every load of pre-trained weights into a detector."""
import logging
import os

from ..engine.checkpoint import load_checkpoint
from ..engine.weights import load_planned, plan_transfer, spconv_weight_keys, unwrap_model
from .encoder import ENCODER_PREFIXES, PretrainedLoadError, encoder_prefixes_of, mismatch_hints

_LOG = logging.getLogger(__name__)


def load_encoder_weights(model, filename, logger=None, strict=True, encoder_prefixes=ENCODER_PREFIXES):
    """Load pre-trained weights into a detector, reporting per module and failing loudly on the encoder.

    Weights load by exact name and shape (spconv 1.x weights are converted first, as OpenPCDet does). Logs
    `<module>: loaded/total` for every top-level module of the model, then `==> Done (loaded n/N)`. With
    strict=True, raises PretrainedLoadError before changing the model if any weight under `encoder_prefixes`
    would not be updated; the message names each one with its expected and found shape.
    """
    logger = logger or _LOG
    filename = os.fspath(filename)
    model = unwrap_model(model)
    state = load_checkpoint(filename)
    source = state["model_state"]
    target = model.state_dict()
    plan = plan_transfer(target, source, spconv_weight_keys(model))
    logger.info("==> Loading pre-trained weights from %s (version: %s)", filename, state.get("version"))
    encoder = encoder_prefixes_of(target, encoder_prefixes)
    for prefix, (done, total) in plan.per_prefix().items():
        if prefix not in encoder:
            logger.info("%s: %d/%d", prefix, done, total)
    try:
        report = load_planned(model, plan, source, filename, logger=logger, strict=strict, report_prefixes=encoder)
    except ValueError as err:
        lines = [f"pre-trained encoder weights do not fit this detector: {err}"]
        lines += [f"  hint: {h}" for h in mismatch_hints(plan, target, source)]
        lines.append("  (set MODEL.PRETRAINED_STRICT: False to load the weights that match anyway)")
        raise PretrainedLoadError("\n".join(lines)) from None
    not_updated = plan.not_updated(encoder)
    if not_updated:
        logger.warning("PRETRAINED_STRICT is False: %d encoder weights keep their initial values", len(not_updated))
    return report
