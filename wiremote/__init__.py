"""wiremote: where to place the functions that remote-control a wheeled robot over a wireless link.

Layers, each a subpackage, imports pointing down only (pyproject's import-linter contract):
cli → analysis → runs → sim → config | wire → nodes → model → topology → netem.
"""

__version__ = "0.1.0"
