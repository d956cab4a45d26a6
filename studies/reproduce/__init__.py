"""The reproduction of the paper's simulation section (``canflock reproduce``)."""
