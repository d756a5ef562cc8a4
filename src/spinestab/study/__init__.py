"""Running scenarios and writing what they produce: scenario runs, result folders, the q
study, the paper comparison and ``spinestab reproduce``."""
