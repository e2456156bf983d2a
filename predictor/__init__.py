"""The predictor: a fast image-only road segmenter trained on the autolabels.

models (arch registry over torchvision builders, local weights files), config (TrainConfig),
data (autolabel dirs, the by-sequence split, the dataset), augment, train, checkpoint,
predict; train_cli / predict_cli back ``roadtrace train`` / ``roadtrace predict``.
"""
