"""activeface: a camera that moves to see better before it runs face recognition.

The top-level package is the core shared by every component (configuration helpers, the
recognition decision rule, the command line). Components live in subpackages:
``activeface.server`` (recognition service) and ``activeface.client`` (edge side).
"""

__version__ = "0.1.0"
