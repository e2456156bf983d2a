"""Export: a trained checkpoint to a verified ONNX file that follows the contract.

config (ExportConfig), onnx_export (the export and its staging), verify (contract, parity,
frames), quantize (int8); cli backs ``export-onnx`` and ``roadtrace export-onnx``.
"""
