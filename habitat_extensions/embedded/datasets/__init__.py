"""R2R-VLNCE-format datasets for the embedded world: instruction templates, generator, validator.

The files written follow VLN-CE's ``R2R_VLNCE_v1-3`` layout exactly, so habitat-lab's stock ``R2RVLN-v1``
loader reads them and switching to the real data only changes paths.
"""
