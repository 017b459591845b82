backend: none
eval_image: false
