"""Data sources that are not a recording: the synthetic winter world (``synthetic``)."""
