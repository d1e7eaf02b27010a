"""TES: temporal event stereo via joint learning with stereoscopic flow (Cho, Kang, Yoon, ECCV 2024).

Modules: ``config`` (network configurations), ``ops`` (the four tes operators, torch reference and
ONNX export), ``network`` (Table B1), ``losses`` (stereo, TDC, contrast), ``data`` (voxel grids and
dataset readers), ``synth`` (synthetic stereo events), ``train``, ``export`` (ONNX + golden),
``flops`` (parameter and multiply-add counts).
"""

__version__ = "0.1.0"
