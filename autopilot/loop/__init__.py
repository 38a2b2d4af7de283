"""The flight loop: the 10 Hz schedule and its policies (stale state, modes, repeats, report),
with its links, clock and wait injected. May import everything in ``autopilot``.
"""
