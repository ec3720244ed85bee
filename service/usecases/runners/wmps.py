"""wMPS job runners (filled in with the wMPS engine)."""

RUNNERS: dict = {}
