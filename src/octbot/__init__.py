"""octbot: control software of a robotically-aligned OCT scanner."""

__version__ = "0.1.0"
