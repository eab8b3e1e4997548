"""recon — reconstruction of a satellite's actual rotational motion from onboard
magnetometer and angular-rate data (methods of METHODS.md, see README).

Conventions (units, frames, quaternions) are those of ``CONVENTIONS`` in the README:
SI units internally, magnetic field in nT, quaternions scalar-first Hamilton, the
quaternion is the orientation of the body frame x relative to the Greenwich frame Y.
Parameter files: :func:`load_params` (schema in :mod:`recon.params`).
"""

from .params import ParameterError, SatelliteParams, load_params

__version__ = "0.1.0"
__all__ = ["ParameterError", "SatelliteParams", "load_params", "__version__"]
