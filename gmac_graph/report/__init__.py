"""An HTML report of a calibration drawn with matplotlib (Agg, no display): the rig in 3-D and from
above with uncertainty (:mod:`.rig`), per-camera status and weakest direction (:mod:`.status`),
depth and image agreement between camera pairs (:mod:`.depth`), convergence over versions and a
stream's timeline with its events (:mod:`.history`), and the page linking them (:mod:`.page`)."""

from gmac_graph.report.history import parse_history
from gmac_graph.report.page import write_report

__all__ = ["parse_history", "write_report"]
