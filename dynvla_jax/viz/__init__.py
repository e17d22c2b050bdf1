"""Figures users look at: contact sheets, BEV colour maps, top-down scene plots (matplotlib, Agg)."""
