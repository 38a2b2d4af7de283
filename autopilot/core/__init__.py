"""The control core: model, target selection, terminal set, estimator, delay compensation, MPC, controller.

Pure: imports only ``autopilot.params``/``autopilot.errors``, numpy, scipy and the solvers;
no sockets, no clock (a timer is injected), no pymavlink, no zenoh.
"""
