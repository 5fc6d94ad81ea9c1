"""Pictures of masked samples (matplotlib, the `viz` extra, imported only when a picture is drawn)."""
