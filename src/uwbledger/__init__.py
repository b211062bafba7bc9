"""uwbledger: scalable UWB relative localization with ledger-recorded role allocation.

Data flows one way: measurements (``radio``) -> positions (``localization``)
-> roles (``roles``) -> ledger (``ledger``) -> report (``report``). ``sim`` makes
the measurements without hardware, ``io`` reads real recordings and devices,
``ros2`` meets ROS 2 / Foxglove, and ``pipeline`` runs the 5 Hz loop.
"""

__version__ = "0.1.0"
