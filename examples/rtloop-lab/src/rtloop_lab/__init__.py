"""rtloop-lab: kinds of one's own for rtloop, installed beside it and found by their entry
points (``rtloop.controllers``: ``lqr``; ``rtloop.plants``: ``lab_msd``), or named in a config
by import path (``kind = "rtloop_lab.lqr:Lqr"``). No file of rtloop is edited."""
