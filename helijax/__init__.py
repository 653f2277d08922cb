"""helijax: learning aerobatic helicopter dynamics from flight logs (Punjani & Abbeel, ICRA 2015) in JAX."""

__version__ = "0.1.0"
