"""Settings of the gallery's runs that ``docs/conf.py`` names by their dotted name (the
gallery's configuration stays picklable, so Sphinx can cache it)."""

from __future__ import annotations


def tight_figures(gallery_conf, fname) -> None:
    """Before each example, after matplotlib's defaults are restored: save figures with a
    tight bounding box, so that a legend placed beside the axes (``result.plot``) is in
    the image rather than cut off at the figure's edge."""
    import matplotlib

    matplotlib.rcParams["savefig.bbox"] = "tight"


#: The gallery's reading order: the paper first, then what goes beyond it, then your own
#: components. A script not listed here comes after these, in the order of its file name
#: (a new example needs no entry to appear).
READING_ORDER = (
    "plot_paper_synthetic.py",
    "plot_cartpoles.py",
    "plot_bounds.py",
    "plot_every_scheduler.py",
    "plot_channels_and_loss.py",
    "plot_sweep_phase_diagram.py",
    "plot_detection_curve.py",
    "plot_robustness.py",
    "plot_measuring_sensors.py",
    "plot_own_scheduler.py",
    "plot_own_channel.py",
)


class ReadingOrder:
    """Sort key of the gallery's scripts (sphinx-gallery's ``within_subsection_order``):
    :data:`READING_ORDER`, then the others by file name."""

    def __init__(self, src_dir) -> None:
        self.src_dir = src_dir

    def __call__(self, filename: str) -> tuple[int, str]:
        if filename in READING_ORDER:
            return READING_ORDER.index(filename), filename
        return len(READING_ORDER), filename

