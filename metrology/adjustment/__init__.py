"""Least-squares machinery shared by the multilateration and wMPS engines."""
