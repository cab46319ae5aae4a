"""Visualisation: matplotlib figures (``plots``) and rerun recordings (``rerun``).

Nothing is imported here, so ``import paper_repro.viz`` pulls in neither matplotlib nor rerun.
"""
