# thor2exp.models.MLPParams with the reference's Keras settings (spec §5.3): glorot-uniform / zero bias,
# BN momentum 0.01 in PyTorch's convention (= Keras 0.99), eps 1e-3, clipped categorical cross-entropy.
hidden: [512, 256, 128, 64]
dropout: 0.2
output_bn: true
preset: keras              # fills init / bn_momentum / bn_eps / loss when they are null
init: null
bn_momentum: null
bn_eps: null
loss: null
clip_eps: 1.0e-07
