"""The four scenarios by name (thesis 3.3.1: object set x arrangement), and the `pooled` site.

Every list of scenarios in fedgrasp is this one: the `scenarios render` choices, the sites a
federation may hold, the comparison's columns, `eval-grasp --scenarios all`.
"""

from __future__ import annotations

from shared.base.errors import UserError

SCENARIOS = ("prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter")
POOLED = "pooled"  # a site holding all four scenarios' data (the pool and pool-fed backbones)
SITE_SCENARIOS = (*SCENARIOS, POOLED)


def check_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}")
    return name


def site_scenarios(site: str) -> tuple[str, ...]:
    """The scenarios a site's data holds: all four for `pooled`, else the one it names."""
    if site == POOLED:
        return SCENARIOS
    if site not in SCENARIOS:
        raise UserError(f"unknown site scenario {site!r}; valid: {', '.join(SITE_SCENARIOS)}")
    return (site,)
