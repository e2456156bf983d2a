"""What more than one stage shares, importing nothing heavy (numpy and the standard library).

errors (with a ``.field``), atomic file writes; see the submodules.
"""
