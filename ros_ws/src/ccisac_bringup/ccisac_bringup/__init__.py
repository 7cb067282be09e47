"""The CC-ISAC system: the graph spec and launcher, the demo, the offline study and evaluation, figures."""
