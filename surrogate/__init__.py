"""Data shipped with meltcast (installed as ``meltcast.shipped``): see README.md here."""
