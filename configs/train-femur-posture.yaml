# Femur, trained on knees flexed away from their CT's posture too (issues 17, 19, 21):
# the training CTs are knees at 0-30 deg, and the femur-unet checkpoint's matches in one
# view collapse (0-3% inliers) in radiographs flexed 60-90 deg, where the tibia and
# patella overlap the femur as no training image showed -- tracked frames there are
# right (0.1-0.3 mm) but refused, and each refusal costs an init-free search. Half of
# the training groups here are re-posed: the other bones flexed by a uniform draw of
# -20..80 deg about the femur's flexion axis (data.p_articulate, kneereg.data.posture;
# validation stays at the CT's posture, so eval.csv compares with femur-unet's).
# Starts from the shipped femur-unet step-1900 checkpoint, at a third of its rate.
#   kneereg train --config configs/train-femur-posture.yaml [--resume]
base: train-femur-unet.yaml
out_dir: training/femur-posture
init: training/femur-unet/last.pt
steps: 1200
eval_every: 200
data:
  p_articulate: 0.5
  articulate_deg: [-20.0, 80.0]
optim:
  lr: 1.0e-4
