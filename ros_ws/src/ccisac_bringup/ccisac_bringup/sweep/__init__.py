"""``ccisac-sweep``: parameter sweeps of the study on Dask (docs/sweeps.md): the sweep file (:mod:`.spec`), the
(cell, flight) tasks (:mod:`.tasks`), their execution (:mod:`.runner`) and the table and report (:mod:`.report`)."""
