"""Analysis: metrics, the evaluation protocol (Sec. V), tables, figures, the reproduction."""
