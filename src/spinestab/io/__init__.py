"""Files in and out: muscle tables, motion-sample files, files shipped in the package, CSV
tables and atomically published result folders."""
