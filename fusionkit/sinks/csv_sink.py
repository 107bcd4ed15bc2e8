"""`csv`: writes one stream to a CSV file (a header of field names with units, one row per record)."""

from __future__ import annotations

import numpy as np

from ..node import Param, Port, Sink
from ..records import ANY


class CsvSink(Sink):
    name = "csv_sink"
    summary = "Writes one stream of any record type to a CSV file."
    params = (Param("path", "path", io="write", doc="the CSV file to write"),)
    inputs = (Port("stream", (ANY,), doc="the stream to write"),)

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self._fh = None

    def process(self, inputs, t_end):
        ch = inputs["stream"]
        if self._fh is None:
            self._fh = open(self.p["path"], "w")
            cols = ["t [s]"] + [f"{f.name} [{f.unit}]" if f.unit else f.name for f in ch.rtype.fields]
            self._fh.write(",".join(cols) + "\n")
        if len(ch):
            np.savetxt(self._fh, np.column_stack([ch.t, ch.values]), delimiter=",", fmt="%.17g")
        return {}

    def close(self):
        if self._fh is not None:
            self._fh.close()
            self._fh = None
