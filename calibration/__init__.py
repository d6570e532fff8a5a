"""The sensor's ADC curve: fit, apply, the ``cal.toml`` file format and the ``calibrate`` CLI."""
