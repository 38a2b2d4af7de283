"""The wire: MAVLink dialect, frames, the simulator-link codec, setpoints, modes, STATUSTEXT, ports,
signing, parameters and Zenoh key names. Pure functions: imports only ``autopilot.params`` and pymavlink.
"""
