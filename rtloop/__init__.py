"""rtloop: real-time data-acquisition control loops with hardware-in-the-loop emulation.

The first controller is the robust adaptive controller (RAC) of Izadbakhsh & Fateh, "Real-time
robust adaptive control of robots subjected to actuator voltage constraint", Nonlinear Dynamics
(2014). Equation numbers in docstrings, "eq. (n)", are the paper's.
"""

__version__ = "0.1.0"
