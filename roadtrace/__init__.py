"""roadtrace: trajectory-based road autolabeling, a road segmenter, and its services."""
__version__ = "0.1.0"
