"""CRF full vs fast (reduced grid) on synthetic sequences: IoU difference and time.

    python -m bench.crf_check SEQ_DIR [SEQ_DIR ...]      (native sequences with ground truth)

Soft labels come from the real Autolabeler (without CRF); each mode then refines the same
soft label. The fast mode must stay within 0.2 IoU points of the full CRF.
"""
import sys
import time, numpy as np, torch, cv2
torch.set_num_threads(1); cv2.setNumThreads(1)
from roadtrace.labeler.layouts import open_sequence
from roadtrace.labeler.pipeline import Autolabeler
from roadtrace.labeler.crf import binary_label
from roadtrace.labeler.metrics import Confusion, confusion
modes=[("full",None),("fast",0.3),("fast",0.4),("fast",0.5)]
conf={m:Confusion(0,0,0) for m in modes}; tms={m:[] for m in modes}
for d in sys.argv[1:]:
    seq=open_sequence(d); lab=Autolabeler(seq.config, crf=False)
    for i in range(0,len(seq),3):
        f=seq[i]; out=lab.label(f)
        for m in modes:
            t0=time.perf_counter(); mk=binary_label(f.image,out.soft,seq.config,crf=True,mode=m[0],scale=m[1]); tms[m].append(time.perf_counter()-t0)
            conf[m]=conf[m]+confusion(mk,f.gt_mask)
full=conf[("full",None)].scores()["iou"]
for m in modes:
    s=conf[m].scores()["iou"]; print(m, f"IoU {100*s:.2f}  diff {100*(s-full):+.2f}  ms {1000*np.median(tms[m]):.0f}")
