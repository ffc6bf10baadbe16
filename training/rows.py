"""The rows of ``activeface eval table1|table2`` (light: the CLI lists them without the sim)."""

from __future__ import annotations

from typing import Literal, get_args

RowName = Literal["static", "rule_paper", "rule_search", "proposed", "oracle", "rule_based"]
"""A row as ``--methods`` takes it (``rule_based``: an alias)."""
METHODS = get_args(RowName)[:-1]
"""The rows, in report order."""
ALIASES = {"rule_based": "rule_search"}
"""Old row names still accepted, and written to the JSON beside the row they name."""
EDGE_CONTROLLER = {
    "static": "static",
    "rule_paper": "rule-paper",
    "rule_search": "rule",
    "proposed": "policy",
}
"""The ``activeface edge --controller`` that flies each row (the oracle flies nothing)."""
PAPER_ROWS = {"static": "static", "rule_paper": "rule_based", "proposed": "proposed"}
"""Our rows the paper has, with the paper's names (its rule-based agent is ``rule_paper``)."""
