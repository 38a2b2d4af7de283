"""The links: UDP/TCP endpoints and the MAVLink link, the Zenoh session, flight-log and tlog writers.

Imports the wire; never the core or the loop.
"""
