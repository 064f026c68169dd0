#!/usr/bin/env python3
"""Calls a shapepose server's Open Inference Protocol (KServe v2) with Triton's HTTP client
(tritonclient[http], a client nobody here wrote), for tests/serve.rs to compare with /v1.

Usage: open_inference.py HOST:PORT IMAGE.f32 PREFERRED.f32
The images are raw little-endian float32 arrays of shape [1, 120, 120, 3] (HWC, values in [0, 1]).
Prints one JSON object with every answer.
"""
import json
import sys

import numpy as np
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException


def main():
    url, image_path, preferred_path = sys.argv[1:4]
    image = np.fromfile(image_path, dtype="<f4").reshape(1, 120, 120, 3)
    preferred = np.fromfile(preferred_path, dtype="<f4").reshape(1, 120, 120, 3)
    client = httpclient.InferenceServerClient(url=url)

    def call(model, inputs, outputs, binary, parameters=None):
        tensors = []
        for name, array in inputs:
            tensor = httpclient.InferInput(name, list(array.shape), "FP32")
            tensor.set_data_from_numpy(array.astype(np.float32), binary_data=binary)
            tensors.append(tensor)
        requested = [httpclient.InferRequestedOutput(n, binary_data=False) for n in outputs]
        result = client.infer(model, tensors, outputs=requested, parameters=parameters)
        return {n: result.as_numpy(n).tolist() for n in outputs}

    action = np.array([[0.2, 0.0, 0.1, 0.0, 0.2588, 0.0, 0.9659]], dtype=np.float32)
    answers = {
        "live": client.is_server_live(),
        "ready": client.is_server_ready(),
        "model_ready": client.is_model_ready("can-vaesp-encode"),
        "metadata": client.get_model_metadata("can-vaesp-plan"),
        "encode_json": call("can-vaesp-encode", [("IMAGE", image)], ["MEAN", "LOG_VAR"], False),
        "encode_binary": call(
            "can-vaesp-encode",
            [("IMAGE", np.concatenate([image, preferred]))],
            ["MEAN", "LOG_VAR"],
            True,
        ),
        "predict": call(
            "can-vaesp-predict",
            [("IMAGE", image), ("ACTION", action)],
            ["MEAN", "NEXT_POSE", "IMAGE"],
            True,
        ),
        "plan": call(
            "can-vaesp-plan",
            [("IMAGE", image), ("PREFERRED_IMAGE", preferred)],
            ["ACTION", "VIEWPOINT", "EFE"],
            True,
            parameters={"candidates": 500, "seed": 3},
        ),
    }
    for name, inputs in [
        ("can-vaesp-dance", [("IMAGE", image)]),
        ("can-vaesp-encode", [("IMAGE", image[:, :60])]),
    ]:
        try:
            call(name, inputs, ["MEAN"], True)
            answers.setdefault("errors", []).append(None)
        except InferenceServerException as error:
            answers.setdefault("errors", []).append(str(error))
    print(json.dumps(answers))


if __name__ == "__main__":
    main()
