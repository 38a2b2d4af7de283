"""The simulated tethered-load vehicle: nonlinear dynamics, disturbances and its MAVLink link."""
