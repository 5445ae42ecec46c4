"""The SLAM core: records in, estimates out; no files, no clocks, no metrics."""
