"""The real-time core (``stringpose core``): the 1 kHz loop (board read -> counts -> lengths -> FK -> one sample
per tick), its commands between ticks, and the poses, status and queryables on Zenoh (README.md here: the rules)."""
