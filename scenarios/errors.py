"""The one typed error of the scenarios package."""

from __future__ import annotations

from vogs_cp.errors import VogsCpError


class ScenarioError(VogsCpError):
    """A dataset file or folder that cannot be read: the message names the path and the problem."""
