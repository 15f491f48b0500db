# D_Clu (not in the paper, nn/clutter.py): learns how much denser the false alarms lie around the POs than BP's
# uniform clutter density, and scales each measurement's messages by the inverse (trained by L_C).
_target_: nebp_lightning.nn.clutter.ClutterNetwork
_partial_: true
hidden: [32, 32]
cross: false                # also read how far the nearest established PO of another class lies, and its class
                            # (nn/features.py point_cross_proximity: a box of the wrong class lies on its object's PO)
lr: 1.0e-2                  # its learning rate: its log ratios reach 5 within a few hundred steps only at this rate
