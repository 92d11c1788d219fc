"""LeRobot v3.0 datasets: the layout (`layout`), a pyarrow/PyAV reader (`reader`), the export of human
episodes (`export`) and robot datasets for fine-tuning (`robot`)."""
