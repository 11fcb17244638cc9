"""The algorithms a run trains with (SPEC 1.2): CPB, CRM, RS and CRM-RS, named only here.

An :class:`Algorithm` says whether it learns from the counterfactual rows of every RM state
(``counterfactual``: CRM, CRM-RS) or from the real row only, whether the RM reward is shaped
by the RM potential (``shaped``: RS, CRM-RS), and which drivers (:mod:`rmjax.train.drivers`)
refuse it (the on-policy and hierarchical ones learn from the real row only, so they refuse
the counterfactual algorithms). :meth:`Algorithm.check` is the one place that refuses a
combination; :func:`get` looks a name up, :data:`NAMES` lists them (the config's ``algo``
and the CLI's ``--algo``). The rows each algorithm trains on are built in
:mod:`rmjax.experience.rows`; the run's RS potential is :func:`rmjax.experience.run_rm`.
"""

from __future__ import annotations

import dataclasses

from rmjax.errors import UserError

# The drivers (rmjax.agents.base.DRIVERS) that learn from the policy's own real rows only, and
# why they refuse a counterfactual algorithm; the online and off-policy drivers accept all.
REAL_ROW_ONLY = {
    "hierarchical": ("--algo {algo} does not combine with learner '{learner}', which already "
                     "learns every option off-policy from every step (use --algo cpb for HRM "
                     "or --algo rs for HRM with RM shaping)"),
    "on-policy": ("--algo {algo}: CRM needs an off-policy learner (its counterfactual rows are "
                  "not the current policy's experience); learner '{learner}' is on-policy: "
                  "use --algo cpb or rs"),
}


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    counterfactual: bool  # every RM state's row of each step, not the real row only
    shaped: bool  # the RM reward plus gamma * Phi(u') - Phi(u), Phi = V under gamma_rs

    @property
    def base(self) -> str:
        """The rows it stores and samples: ``crm`` (counterfactual) or ``cpb`` (the real row)."""
        return "crm" if self.counterfactual else "cpb"

    @property
    def refused_by(self) -> tuple[str, ...]:
        """The drivers that do not accept it (a learner's ``LearnerSpec.driver``)."""
        return tuple(REAL_ROW_ONLY) if self.counterfactual else ()

    def accepts(self, driver: str) -> bool:
        return driver not in self.refused_by

    def check(self, driver: str | None = None, learner: str = "", *, shaping: str = "none",
              source: str = "config") -> None:
        """A one-line :class:`UserError` where this algorithm does not combine with the
        ``driver`` of ``learner``, or with abstract-MDP ``shaping``."""
        if shaping == "abstract-mdp" and self.shaped:
            plain = " or ".join(a.name for a in ALGORITHMS.values() if not a.shaped)
            raise UserError(f"{source}: shaping = \"abstract-mdp\" combines with --algo {plain} "
                            f"only (got '{self.name}'; RS already shapes with the RM's own "
                            "potential)")
        if driver is not None and not self.accepts(driver):
            raise UserError(REAL_ROW_ONLY[driver].format(algo=self.name, learner=learner))


ALGORITHMS = {a.name: a for a in (
    Algorithm("cpb", counterfactual=False, shaped=False),
    Algorithm("crm", counterfactual=True, shaped=False),
    Algorithm("rs", counterfactual=False, shaped=True),
    Algorithm("crm-rs", counterfactual=True, shaped=True),
)}
NAMES = tuple(ALGORITHMS)
BASES = tuple(dict.fromkeys(a.base for a in ALGORITHMS.values()))  # ("cpb", "crm")
DEFAULT = "crm"


def get(name: str) -> Algorithm:
    """The algorithm called ``name`` (``ValueError`` for an unknown one)."""
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown algorithm '{name}': expected one of {list(NAMES)}") from None


def default_for(driver: str | None) -> str:
    """A run's algorithm when it names none: :data:`DEFAULT` (CRM), or ``cpb`` for a driver
    that CRM does not combine with (``None``: a driver not known yet)."""
    if driver is None or ALGORITHMS[DEFAULT].accepts(driver):
        return DEFAULT
    return "cpb"
