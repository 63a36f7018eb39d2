"""The ONNX reference implementation on an exported model, for tests/integration/onnx.rs.

Usage: onnx_reference.py MODEL [OBS:ROWS:COLS ...]
Checks MODEL with onnx.checker (full check: types and shapes inferred), then prints one JSON
object: what the model declares and, for each OBS file (ROWS x COLS float32, little-endian,
row-major), the actions onnx.reference computes for those observations.
"""

import json
import sys

import numpy as np
import onnx
from onnx.reference import ReferenceEvaluator


def main() -> None:
    model = onnx.load(sys.argv[1])
    onnx.checker.check_model(model, full_check=True)
    graph = model.graph
    run = ReferenceEvaluator(model)
    actions = []
    for spec in sys.argv[2:]:
        path, rows, cols = spec.rsplit(":", 2)
        obs = np.fromfile(path, dtype="<f4").reshape(int(rows), int(cols))
        (out,) = run.run(None, {"obs": obs})
        actions.append(out.astype(np.float64).tolist())
    declared = {
        "ir_version": model.ir_version,
        "producer_name": model.producer_name,
        "opset_import": [[o.domain, o.version] for o in model.opset_import],
        "metadata_props": [[p.key, p.value] for p in model.metadata_props],
        "inputs": [i.name for i in graph.input],
        "outputs": [o.name for o in graph.output],
        "initializers": [t.name for t in graph.initializer],
        "ops": [n.op_type for n in graph.node],
        "actions": actions,
    }
    print(json.dumps(declared))


if __name__ == "__main__":
    main()
