"""One status vocabulary for every estimator and the magnetometer check.

A result carries a :class:`Status` and a free-text message saying why (the number that decided
it). ``Status`` is a ``str`` enum, so ``fit.status == "ok"`` and netCDF string variables keep
working; :func:`flag_attributes` gives the CF ``flag_values``/``flag_meanings`` of a product's
integer status variable.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["Status", "flag_attributes"]


class Status(StrEnum):
    """Outcome of one fit (an interval, a filter step, a sensor pair)."""

    OK = "ok"
    TOO_FEW_SAMPLES = "too_few_samples"
    NO_DATA = "no_data"
    UNOBSERVABLE = "unobservable"
    NOT_CONVERGED = "not_converged"
    BAD_FIT = "bad_fit"
    INTEGRATION_FAILED = "integration_failed"
    DIVERGED = "diverged"

    def __str__(self) -> str:  # the value, as written into products and messages
        return self.value

    @property
    def meaning(self) -> str:
        """One line on what the status means."""
        return _MEANINGS[self]


_MEANINGS = {
    Status.OK: "converged; statistics consistent with the assumed noise",
    Status.TOO_FEW_SAMPLES: "fewer usable samples than the method needs",
    Status.NO_DATA: "the sensor or span holds no valid sample",
    Status.UNOBSERVABLE: "the data do not determine the unknowns (condition number or spread too small)",
    Status.NOT_CONVERGED: "the iterations did not converge",
    Status.BAD_FIT: "converged, but the residuals are far larger than the noise: the model does not fit",
    Status.INTEGRATION_FAILED: "the motion equations could not be integrated from this state",
    Status.DIVERGED: "the filter's innovations left their statistical band",
}


def flag_attributes() -> dict:
    """CF attributes of an integer status variable holding the index of each :class:`Status`."""
    members = list(Status)
    return {"flag_values": list(range(len(members))), "flag_meanings": " ".join(m.value for m in members),
            "long_name": "fit status: " + "; ".join(f"{m.value} = {m.meaning}" for m in members)}
