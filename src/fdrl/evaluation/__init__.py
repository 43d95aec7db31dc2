"""Evaluation and report (section 4.3-4.5): Table 2 stability metrics, Fig. 4 curves, Fig. 5 weights."""
