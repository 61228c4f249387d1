# Per-file agreement of --backend onnx with torch (pred_class, confidence) on four real ALS files:
#   bash experiments/onnx_agreement.sh > experiments/results/onnx_agreement.txt
set -e
here=$(cd "$(dirname "$0")" && pwd)
cd "${TMPDIR:-/tmp}"
fgcloud export -q -o ${TMPDIR:-/tmp}/final.onnx --force
for f in ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz nl/ahn_2386_9702.laz dk/1km_6076_548.laz ign/test_semis_2023_0292_6833_LA93_IGN69.laz; do
  src=$here/../../shared/data/als/$f
  fgcloud segment $src -o /tmp/ag_t.laz --write extra-dim --probabilities -q --force
  fgcloud segment $src -o /tmp/ag_o.laz --weights ${TMPDIR:-/tmp}/final.onnx --write extra-dim --probabilities -q --force
  python -c "
import laspy, numpy as np
a=laspy.read('/tmp/ag_t.laz'); b=laspy.read('/tmp/ag_o.laz')
pa=np.asarray(a['pred_class']); pb=np.asarray(b['pred_class'])
print('$f', len(pa), 'agree %.5f' % (pa==pb).mean(), 'differ', int((pa!=pb).sum()), 'max |dconf| %.2e' % np.abs(np.asarray(a['confidence'])-np.asarray(b['confidence'])).max())"
done
