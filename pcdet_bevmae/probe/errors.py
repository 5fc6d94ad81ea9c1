"""The probe's error: what it raises when it cannot run as asked (no torch, so that `--report` stays light)."""


class ProbeError(ValueError):
    """The probe cannot run as asked; the message says what to change."""
