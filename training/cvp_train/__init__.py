"""Training, export and reference toolkit for the cvp demo bundle."""
