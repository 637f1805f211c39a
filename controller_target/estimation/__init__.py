"""Estimators of the firmware beyond the HAL's filtered difference: velocity observers."""
