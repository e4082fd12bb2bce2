"""matplotlib for the simulator's and the tools' figures (the sim extra; never on the vehicle)."""


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt
