"""System-identification data: excite the plant, record it, write the dataset file and its plot."""
