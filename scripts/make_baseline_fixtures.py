"""Makes the baseline encoders' reference fixtures in crates/asolv-encoders/tests/fixtures/baselines/
with the original libraries: torchvision's ResNet (BasicBlock and Bottleneck) and open_clip's
VisionTransformer (the OpenAI CLIP image tower's layout). Weights are random and the networks
narrow (base width 8 instead of 64, a 64-wide 2-block ViT), so the files stay small; the layer
structure, parameter names and file formats are the official ones:

- resnet_bottleneck.pth     torchvision state_dict (resnet50-19c8e357.pth's format)
- moco_bottleneck.pth.tar   MoCo v2 checkpoint: {epoch, arch, state_dict: module.encoder_q.* with
                            the MLP fc, module.encoder_k.*, module.queue, module.queue_ptr}, optimizer}
- byol_basic.pt             TOTO's BYOL file: {'model_state_dict': torchvision resnet18 state_dict}
- clip_visual.pt            open_clip-style state_dict, image tower under visual.*
- clip_visual_jit.pt        TorchScript archive (OpenAI's released ViT-B-32.pt is one), fp16
                            weights as OpenAI ships them
- preprocess.safetensors    a rendered-size 240x320 frame (input.frame, 0..255) and TOTO's transform
                            of it (ToTensor, Resize((224, 224)), Normalize(ImageNet)): output.imagenet
- *.safetensors             input.image (normalised, B x 3 x H x W) and output.features (B x dim)
                            with metadata {component: "baseline", encoder, weights_file, ...}

    python scripts/make_baseline_fixtures.py   # needs torch, torchvision, open_clip_torch, safetensors
"""
import copy
import json
from pathlib import Path

import torch
from torch import nn
from safetensors.torch import save_file
from torchvision.models.resnet import BasicBlock, Bottleneck, ResNet
from open_clip.model import VisionTransformer
from open_clip.transformer import QuickGELU

OUT = Path(__file__).resolve().parent.parent / "crates/asolv-encoders/tests/fixtures/baselines"


def narrow_resnet(block, layers, width):
    """torchvision's ResNet with every stage `width / 64` as wide: the same blocks, names and
    forward; only the channel counts shrink."""
    model = ResNet(block, layers, num_classes=10)
    model.inplanes = width
    model.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
    model.bn1 = nn.BatchNorm2d(width)
    model.layer1 = model._make_layer(block, width, layers[0])
    model.layer2 = model._make_layer(block, 2 * width, layers[1], stride=2)
    model.layer3 = model._make_layer(block, 4 * width, layers[2], stride=2)
    model.layer4 = model._make_layer(block, 8 * width, layers[3], stride=2)
    model.fc = nn.Linear(8 * width * block.expansion, 10)
    # Batch-norm statistics and affine terms away from their identity defaults, so that a port
    # that ignores any of them fails.
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.weight.data = 0.5 + torch.rand(n)
            m.bias.data = 0.2 * torch.randn(n)
            m.running_mean = 0.2 * torch.randn(n)
            m.running_var = 0.5 + torch.rand(n)
            m.num_batches_tracked.fill_(7)
    return model.eval()


def pooled_features(model, x):
    """The encoder's output: the global-average-pooled features, fc replaced by identity."""
    fc = model.fc
    model.fc = nn.Identity()
    with torch.no_grad():
        y = model(x)
    model.fc = fc
    return y


def meta(**kv):
    return {k: json.dumps(v) for k, v in kv.items()}


def resnets():
    x = torch.randn(2, 3, 64, 80)
    r50 = narrow_resnet(Bottleneck, [2, 1, 1, 1], 8)
    feats = pooled_features(r50, x)
    torch.save(r50.state_dict(), OUT / "resnet_bottleneck.pth")
    tensors = {"input.image": x, "output.features": feats}
    save_file(tensors, OUT / "resnet_bottleneck.safetensors",
              meta(component="baseline", encoder="resnet50", weights_file="resnet_bottleneck.pth",
                   layers=[2, 1, 1, 1], width=8))

    # MoCo v2 keeps torchvision's names under module.encoder_q, with fc an MLP (2048-2048-128).
    q = {f"module.encoder_q.{k}": v for k, v in r50.state_dict().items() if not k.startswith("fc.")}
    dim = 8 * 8 * 4
    q["module.encoder_q.fc.0.weight"] = torch.randn(dim, dim)
    q["module.encoder_q.fc.0.bias"] = torch.randn(dim)
    q["module.encoder_q.fc.2.weight"] = torch.randn(16, dim)
    q["module.encoder_q.fc.2.bias"] = torch.randn(16)
    k = {key.replace("encoder_q", "encoder_k"): v + 1.0 for key, v in q.items()}
    state = {**q, **k, "module.queue": torch.randn(16, 32), "module.queue_ptr": torch.zeros(1, dtype=torch.long)}
    torch.save({"epoch": 800, "arch": "resnet50", "state_dict": state, "optimizer": {"state": {}, "param_groups": []}},
               OUT / "moco_bottleneck.pth.tar")
    save_file(tensors, OUT / "moco_bottleneck.safetensors",
              meta(component="baseline", encoder="moco", weights_file="moco_bottleneck.pth.tar"))

    x = torch.randn(2, 3, 64, 64)
    r18 = narrow_resnet(BasicBlock, [2, 1, 1, 1], 8)
    torch.save({"model_state_dict": r18.state_dict()}, OUT / "byol_basic.pt")
    save_file({"input.image": x, "output.features": pooled_features(r18, x)}, OUT / "byol_basic.safetensors",
              meta(component="baseline", encoder="byol", weights_file="byol_basic.pt", layers=[2, 1, 1, 1], width=8))


class ClipImageTower(nn.Module):
    """What a CLIP checkpoint holds of the image side: the tower under `visual`."""

    def __init__(self, visual):
        super().__init__()
        self.visual = visual
        self.logit_scale = nn.Parameter(torch.tensor(4.6052))

    def forward(self, image):
        return self.visual(image)


def clip():
    visual = VisionTransformer(image_size=64, patch_size=16, width=128, layers=2, heads=2, mlp_ratio=4.0,
                               output_dim=32, act_layer=QuickGELU).eval()
    with torch.no_grad():
        for p in visual.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model = ClipImageTower(visual).eval()
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        feats = model(x)
    torch.save(model.state_dict(), OUT / "clip_visual.pt")
    save_file({"input.image": x, "output.features": feats}, OUT / "clip_visual.safetensors",
              meta(component="baseline", encoder="clip", weights_file="clip_visual.pt"))

    # OpenAI's release: a TorchScript archive with fp16 weights, which clip.load turns into
    # float32; the reference is the same tower on the fp16-rounded weights.
    traced = torch.jit.trace(copy.deepcopy(model), x).half()
    traced.save(str(OUT / "clip_visual_jit.pt"))
    model.load_state_dict({k: v.half().float() for k, v in model.state_dict().items()})
    with torch.no_grad():
        feats = model(x)
    save_file({"input.image": x, "output.features": feats}, OUT / "clip_visual_jit.safetensors",
              meta(component="baseline", encoder="clip", weights_file="clip_visual_jit.pt"))


def preprocess():
    from torchvision import transforms as T
    # A smooth frame with edges, as a render has.
    y, x = torch.meshgrid(torch.arange(240.0), torch.arange(320.0), indexing="ij")
    frame = torch.stack([(x * 0.8) % 256, (y * 1.07) % 256, ((x // 40 + y // 30) % 2) * 200 + 20], dim=-1).round().to(torch.uint8)
    transform = T.Compose([T.ToTensor(), T.Resize((224, 224)),
                           T.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])])
    out = transform(frame.numpy())
    save_file({"input.frame": frame.float(), "output.imagenet": out.contiguous()}, OUT / "preprocess.safetensors",
              meta(component="preprocess", transform="TOTO: ToTensor, Resize((224,224)), Normalize(ImageNet)"))


if __name__ == "__main__":
    torch.manual_seed(0)
    OUT.mkdir(parents=True, exist_ok=True)
    resnets()
    clip()
    preprocess()
    for p in sorted(OUT.iterdir()):
        print(f"{p.stat().st_size:>9}  {p.relative_to(OUT.parent.parent.parent.parent.parent)}")
