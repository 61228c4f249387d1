"""Metrics: confusion matrix, OA, IoU."""
