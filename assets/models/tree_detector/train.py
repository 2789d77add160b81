#!/usr/bin/env python3
"""Train linescout's tree detector and export it to ONNX.

A small single-stage, anchor-free detector in the TTFNet / CenterNet family, trained from scratch (no
pretrained weights can be fetched here) on the roboflow_trees boxes of ../shared/data/vegetation, split by
capture day so near-duplicate photos of one day never straddle train and test.

    python train.py --data ../../../../shared/data/vegetation/roboflow_trees --minutes 30 --threads 1

writes: tree_detector.onnx, split_{train,val,test}.txt, train_log.jsonl and metrics.json. The ONNX model takes
`image` float32 [1,3,192,192] RGB in 0..1 (letterboxed, grey 114/255 padding, centred) and returns
`heat` [1,1,24,24] (sigmoid tree-centre score) and `ltrb` [1,4,24,24] (distances in input pixels from the cell
centre ((j+0.5)*8, (i+0.5)*8) to the box's left, top, right, bottom edges). The Rust side (src/trees/) decodes
exactly as `decode()` below.
"""
import argparse
import csv
import json
import math
import os
import random
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image, ImageEnhance

INPUT = 192
STRIDE = 8
GRID = INPUT // STRIDE
PAD = 114


# ----------------------------------------------------------------------------------------------- data

def load_roboflow(root):
    """(images, boxes by image, capture_date by image) from the folder's manifest.csv and boxes.csv."""
    dates = {}
    with open(os.path.join(root, "manifest.csv")) as f:
        for row in csv.DictReader(f):
            dates[row["image"]] = row["capture_date"]
    boxes = {name: [] for name in dates}
    with open(os.path.join(root, "boxes.csv")) as f:
        for row in csv.DictReader(f):
            boxes[row["image"]].append(
                [float(row["xmin"]), float(row["ymin"]), float(row["xmax"]), float(row["ymax"])]
            )
    return sorted(dates), boxes, dates


def split_by_day(images, dates, seed, val_frac, test_frac):
    """Whole capture days go to one split: photos of one day are near-duplicates."""
    days = sorted(set(dates[i] for i in images))
    rng = random.Random(seed)
    rng.shuffle(days)
    per_day = {d: [i for i in images if dates[i] == d] for d in days}
    n = len(images)
    test, val, train = [], [], []
    for d in days:
        if len(test) < test_frac * n:
            test += per_day[d]
        elif len(val) < val_frac * n:
            val += per_day[d]
        else:
            train += per_day[d]
    return sorted(train), sorted(val), sorted(test)


def letterbox(img, size=INPUT):
    """Resize keeping the aspect ratio, centred on grey. Returns (canvas, scale, pad_x, pad_y)."""
    w, h = img.size
    s = min(size / w, size / h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    canvas = Image.new("RGB", (size, size), (PAD, PAD, PAD))
    px, py = (size - nw) // 2, (size - nh) // 2
    canvas.paste(img.resize((nw, nh), Image.BILINEAR), (px, py))
    return canvas, s, px, py


def augment(img, boxes, rng):
    """Random crop / zoom-out with random aspect, flip and colour jitter; boxes follow (pixels)."""
    w, h = img.size
    boxes = np.array(boxes, dtype=np.float32).reshape(-1, 4)
    if rng.random() < 0.25:
        # zoom out: the tree becomes smaller in the frame, as from farther away
        f = rng.uniform(1.0, 1.8)
        cw, ch = int(w * f * rng.uniform(0.8, 1.25)), int(h * f * rng.uniform(0.8, 1.25))
        cw, ch = max(cw, w), max(ch, h)
        ox, oy = rng.randint(0, cw - w), rng.randint(0, ch - h)
        mean = tuple(int(v) for v in np.asarray(img).reshape(-1, 3).mean(0))
        canvas = Image.new("RGB", (cw, ch), mean)
        canvas.paste(img, (ox, oy))
        img, boxes = canvas, boxes + np.array([ox, oy, ox, oy], dtype=np.float32)
    else:
        area = rng.uniform(0.45, 1.0) * w * h
        ar = math.exp(rng.uniform(math.log(0.6), math.log(1.7)))
        cw = int(min(w, math.sqrt(area * ar)))
        ch = int(min(h, math.sqrt(area / ar)))
        ox, oy = rng.randint(0, w - cw), rng.randint(0, h - ch)
        img = img.crop((ox, oy, ox + cw, oy + ch))
        orig = boxes.copy()
        boxes = boxes - np.array([ox, oy, ox, oy], dtype=np.float32)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, cw)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, ch)
        a0 = (orig[:, 2] - orig[:, 0]) * (orig[:, 3] - orig[:, 1])
        a1 = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        keep = (a1 >= 0.45 * a0) & (boxes[:, 2] - boxes[:, 0] > 8) & (boxes[:, 3] - boxes[:, 1] > 8)
        boxes = boxes[keep]
    if rng.random() < 0.5:
        img = img.transpose(Image.FLIP_LEFT_RIGHT)
        W = img.size[0]
        boxes = boxes[:, [2, 1, 0, 3]] * np.array([-1, 1, -1, 1], dtype=np.float32) + np.array(
            [W, 0, W, 0], dtype=np.float32
        )
    img = ImageEnhance.Brightness(img).enhance(rng.uniform(0.65, 1.35))
    img = ImageEnhance.Contrast(img).enhance(rng.uniform(0.7, 1.3))
    img = ImageEnhance.Color(img).enhance(rng.uniform(0.5, 1.5) if rng.random() > 0.1 else 0.0)
    return img, boxes


def to_input(img, boxes):
    """Letterbox to the network input; (CHW float tensor in 0..1, boxes in input pixels)."""
    canvas, s, px, py = letterbox(img)
    b = np.array(boxes, dtype=np.float32).reshape(-1, 4) * s + np.array([px, py, px, py], dtype=np.float32)
    x = torch.from_numpy(np.asarray(canvas, dtype=np.float32).transpose(2, 0, 1) / 255.0)
    return x, b


def targets(boxes):
    """TTFNet targets: Gaussian centre heatmap; box targets + weights inside each box's Gaussian."""
    heat = np.zeros((GRID, GRID), np.float32)
    box_t = np.zeros((4, GRID, GRID), np.float32)
    weight = np.zeros((GRID, GRID), np.float32)
    ys, xs = np.mgrid[0:GRID, 0:GRID].astype(np.float32)
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) if len(boxes) else []
    # large boxes first so a small box's targets overwrite a large one's where they overlap
    for k in np.argsort(-np.asarray(areas)):
        x1, y1, x2, y2 = boxes[k]
        bw, bh = (x2 - x1) / STRIDE, (y2 - y1) / STRIDE
        cx, cy = (x1 + x2) / 2 / STRIDE - 0.5, (y1 + y2) / 2 / STRIDE - 0.5
        sx, sy = max(0.54 * bw / 6, 0.3), max(0.54 * bh / 6, 0.3)
        g = np.exp(-((xs - cx) ** 2) / (2 * sx**2) - ((ys - cy) ** 2) / (2 * sy**2))
        ci, cj = int(np.clip(round(cy), 0, GRID - 1)), int(np.clip(round(cx), 0, GRID - 1))
        g = g / max(g[ci, cj], 1e-6)
        g[ci, cj] = 1.0
        heat = np.maximum(heat, np.minimum(g, 0.999))
        heat[ci, cj] = 1.0  # exactly one positive cell per box
        m = g > 0.05
        # regression weight: Gaussian-shaped, normalised so every box contributes log(area)
        wk = g * m
        wk = wk / max(wk.sum(), 1e-6) * math.log(max(bw * bh * STRIDE * STRIDE, 2.0))
        weight[m] = wk[m]
        box_t[:, m] = np.array([x1, y1, x2, y2], np.float32)[:, None]
    return heat, box_t, weight


class Dataset:
    def __init__(self, root, names, boxes, train, seed=0):
        self.root, self.names, self.boxes, self.train = root, names, boxes, train
        self.rng = random.Random(seed)
        self.cache = {}

    def image(self, name):
        if name not in self.cache:
            img = Image.open(os.path.join(self.root, "images", name)).convert("RGB")
            f = min(1.0, 2 * INPUT / max(img.size))
            if self.train and f < 1.0:
                # augmentation works on a half-size copy (cheaper); boxes are scaled to match in batch()
                img = img.resize((round(img.size[0] * f), round(img.size[1] * f)), Image.BILINEAR)
            self.cache[name] = (img, f if self.train else 1.0)
        return self.cache[name][0]

    def batch(self, names):
        xs, hs, bs, ws = [], [], [], []
        for n in names:
            img = self.image(n)
            b = [[v * self.cache[n][1] for v in box] for box in self.boxes[n]]
            if self.train:
                img, b = augment(img, b, self.rng)
            x, b = to_input(img, b)
            h, bt, w = targets(b)
            xs.append(x)
            hs.append(torch.from_numpy(h))
            bs.append(torch.from_numpy(bt))
            ws.append(torch.from_numpy(w))
        return torch.stack(xs), torch.stack(hs)[:, None], torch.stack(bs), torch.stack(ws)[:, None]


# ---------------------------------------------------------------------------------------------- model

def conv_bn(ci, co, k=3, s=1, g=1):
    return nn.Sequential(nn.Conv2d(ci, co, k, s, k // 2, groups=g, bias=False), nn.BatchNorm2d(co), nn.ReLU(inplace=True))


class TreeNet(nn.Module):
    """Plain 3x3 conv backbone (cheapest to train on 2 CPU cores), a two-level top-down neck, TTFNet heads."""

    def __init__(self, neck=64, head=48):
        super().__init__()
        self.c2 = nn.Sequential(conv_bn(3, 16, 3, 2), conv_bn(16, 32, 3, 2))  # stride 4
        self.c3 = nn.Sequential(conv_bn(32, 64, 3, 2), conv_bn(64, 64))  # stride 8
        self.c4 = nn.Sequential(conv_bn(64, 96, 3, 2), conv_bn(96, 96))  # 16
        self.c5 = nn.Sequential(conv_bn(96, 128, 3, 2), conv_bn(128, 128))  # 32
        # trees fill half the frame: a dilated block widens the stride-32 receptive field to the whole image
        self.ctx = conv_bn(128, 128, 3, 1)
        self.ctx[0].dilation, self.ctx[0].padding = (2, 2), (2, 2)
        self.l5, self.l4, self.l3 = conv_bn(128, neck, 1), conv_bn(96, neck, 1), conv_bn(64, neck, 1)
        self.s4 = conv_bn(neck, neck, 3)
        self.s3 = conv_bn(neck, neck, 3)
        self.hm = nn.Sequential(conv_bn(neck, head, 3), nn.Conv2d(head, 1, 1))
        self.reg = nn.Sequential(conv_bn(neck, head, 3), nn.Conv2d(head, 4, 1))
        nn.init.constant_(self.hm[-1].bias, -4.6)  # prior 0.01: focal loss starts stable
        nn.init.constant_(self.reg[-1].bias, 2.0)  # softplus(2.0)*16 ~ 34 px

    def forward(self, x):
        c3 = self.c3(self.c2(x))
        c4 = self.c4(c3)
        c5 = self.c5(c4)
        c5 = c5 + self.ctx(c5)
        p4 = self.s4(self.l4(c4) + F.interpolate(self.l5(c5), scale_factor=2.0, mode="nearest"))
        p3 = self.s3(self.l3(c3) + F.interpolate(p4, scale_factor=2.0, mode="nearest"))
        return self.hm(p3), F.softplus(self.reg(p3)) * 16.0


class Exported(nn.Module):
    """What goes into the ONNX file: sigmoid scores and ltrb distances in input pixels."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        logits, ltrb = self.net(image)
        return torch.sigmoid(logits), ltrb


def anchor_points():
    j = (torch.arange(GRID, dtype=torch.float32) + 0.5) * STRIDE
    return j[None, :].expand(GRID, GRID), j[:, None].expand(GRID, GRID)  # cx, cy


def losses(logits, ltrb, heat_t, box_t, weight):
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = heat_t.eq(1).float()
    neg = 1 - pos
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - heat_t) ** 4 * neg).sum()
    hm_loss = (pos_loss + neg_loss) / pos.sum().clamp(min=1)
    cx, cy = anchor_points()
    pb = torch.stack([cx - ltrb[:, 0], cy - ltrb[:, 1], cx + ltrb[:, 2], cy + ltrb[:, 3]], 1)
    w = weight[:, 0]
    m = w > 0
    if m.any():
        a = pb.permute(0, 2, 3, 1)[m]
        b = box_t.permute(0, 2, 3, 1)[m]
        giou = generalized_iou(a, b)
        reg_loss = ((1 - giou) * w[m]).sum() / w[m].sum().clamp(min=1e-6)
    else:
        reg_loss = ltrb.sum() * 0
    return hm_loss, reg_loss


def generalized_iou(a, b):
    ix1, iy1 = torch.max(a[:, 0], b[:, 0]), torch.max(a[:, 1], b[:, 1])
    ix2, iy2 = torch.min(a[:, 2], b[:, 2]), torch.min(a[:, 3], b[:, 3])
    inter = (ix2 - ix1).clamp(min=0) * (iy2 - iy1).clamp(min=0)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = aa + ab - inter + 1e-6
    ex1, ey1 = torch.min(a[:, 0], b[:, 0]), torch.min(a[:, 1], b[:, 1])
    ex2, ey2 = torch.max(a[:, 2], b[:, 2]), torch.max(a[:, 3], b[:, 3])
    enclose = (ex2 - ex1) * (ey2 - ey1) + 1e-6
    iou = inter / union
    return iou - (enclose - union) / enclose


# ------------------------------------------------------------------------------------- decode + eval

def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / u if u > 0 else 0.0


def decode(heat, ltrb, scale, px, py, w, h, min_score=0.01, top_k=100, nms_iou=0.5):
    """Peaks (3x3 local maxima) -> boxes in image pixels -> greedy NMS. Mirrors src/trees/."""
    heat = torch.as_tensor(heat).reshape(1, 1, GRID, GRID)
    peaks = (heat == F.max_pool2d(heat, 3, 1, 1)) & (heat >= min_score)
    ii, jj = torch.nonzero(peaks[0, 0], as_tuple=True)
    cand = []
    for i, j in zip(ii.tolist(), jj.tolist()):
        cx, cy = (j + 0.5) * STRIDE, (i + 0.5) * STRIDE
        l, t, r, b = [float(v) for v in ltrb[0, :, i, j]]
        box = [(cx - l - px) / scale, (cy - t - py) / scale, (cx + r - px) / scale, (cy + b - py) / scale]
        box = [min(max(box[0], 0), w), min(max(box[1], 0), h), min(max(box[2], 0), w), min(max(box[3], 0), h)]
        if box[2] > box[0] and box[3] > box[1]:
            cand.append((float(heat[0, 0, i, j]), box))
    cand.sort(key=lambda c: -c[0])
    cand = cand[:top_k]
    kept = []
    for s, b in cand:
        if all(iou(b, k[1]) < nms_iou for k in kept):
            kept.append((s, b))
    return kept


def average_precision(dets, gts, iou_thr=0.5):
    """VOC all-point interpolated AP. dets: [(image, score, box)], gts: {image: [box]}."""
    n_gt = sum(len(v) for v in gts.values())
    used = {k: [False] * len(v) for k, v in gts.items()}
    tp = []
    for img, s, b in sorted(dets, key=lambda d: -d[1]):
        best, bi = 0.0, -1
        for k, g in enumerate(gts.get(img, [])):
            o = iou(b, g)
            if o > best:
                best, bi = o, k
        if best >= iou_thr and not used[img][bi]:
            used[img][bi] = True
            tp.append(1)
        else:
            tp.append(0)
    if n_gt == 0:
        return 0.0
    ctp = np.cumsum(tp)
    rec = ctp / n_gt
    prec = ctp / np.arange(1, len(tp) + 1)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]).sum())


def evaluate(run, ds, names, threshold):
    """run(x [1,3,S,S]) -> (heat, ltrb). Returns mAP@0.5 and precision/recall at `threshold`."""
    dets, gts = [], {}
    for n in names:
        img = ds.image(n)
        x, _ = to_input(img, [])
        canvas, s, px, py = letterbox(img)
        heat, ltrb = run(x[None])
        for score, box in decode(heat, ltrb, s, px, py, img.size[0], img.size[1]):
            dets.append((n, score, box))
        gts[n] = ds.boxes[n]
    ap = average_precision(dets, gts)
    n_gt = sum(len(v) for v in gts.values())
    kept = [d for d in dets if d[1] >= threshold]
    tp = 0
    for n in names:
        used = [False] * len(gts[n])
        for _, s, b in sorted([d for d in kept if d[0] == n], key=lambda d: -d[1]):
            best, bi = 0.0, -1
            for k, g in enumerate(gts[n]):
                o = iou(b, g)
                if o > best:
                    best, bi = o, k
            if best >= 0.5 and not used[bi]:
                used[bi] = True
                tp += 1
    return {
        "images": len(names),
        "map50": ap,
        "precision": tp / len(kept) if kept else 0.0,
        "recall": tp / n_gt if n_gt else 0.0,
    }


# ------------------------------------------------------------------------------------------------ main

def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="roboflow_trees folder (images/, boxes.csv, manifest.csv)")
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    ap.add_argument("--epochs", type=int, default=200, help="upper bound; --minutes usually ends training")
    ap.add_argument("--minutes", type=float, default=40.0, help="wall-clock training budget (LR schedule follows it)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument(
        "--threads", type=int, default=1, help="1 is ~8x faster than 2 on a loaded 2-core machine (measured)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threshold", type=float, default=0.3, help="score threshold for precision/recall")
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--limit", type=int, default=0, help="use only N training images (smoke test)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    images, boxes, dates = load_roboflow(args.data)
    train, val, test = split_by_day(images, dates, args.seed, val_frac=0.15, test_frac=0.17)
    if args.limit:
        train = train[: args.limit]
    os.makedirs(args.out, exist_ok=True)
    for nm, lst in (("train", train), ("val", val), ("test", test)):
        with open(os.path.join(args.out, f"split_{nm}.txt"), "w") as f:
            f.write("\n".join(lst) + "\n")
    days = lambda lst: len(set(dates[i] for i in lst))  # noqa: E731
    print(
        f"split by capture day: train {len(train)} images / {days(train)} days, val {len(val)} / {days(val)}, "
        f"test {len(test)} / {days(test)}",
        flush=True,
    )

    net = TreeNet()
    print(f"parameters: {sum(p.numel() for p in net.parameters())}", flush=True)
    train_ds = Dataset(args.data, train, boxes, train=True, seed=args.seed)
    eval_ds = Dataset(args.data, val + test, boxes, train=False)
    decay = [p for n, p in net.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in net.named_parameters() if p.ndim <= 1]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 5e-4}, {"params": no_decay, "weight_decay": 0}], lr=args.lr)
    steps_per_epoch = math.ceil(len(train) / args.batch)
    total = steps_per_epoch * args.epochs
    warm = steps_per_epoch * 2

    budget_s = args.minutes * 60.0

    def lr_at(step):
        # cosine over whichever runs out first, the epochs or the wall-clock budget (the machine is shared,
        # so the budget decides how many epochs fit)
        if step < warm:
            return args.lr * (step + 1) / warm
        frac = max((step - warm) / max(1, total - warm), (time.time() - t0) / budget_s)
        return args.lr * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))

    def run(x):
        net.eval()
        with torch.no_grad():
            logits, ltrb = net(x)
        return torch.sigmoid(logits), ltrb

    log = open(os.path.join(args.out, "train_log.jsonl"), "w")
    best, best_state, step, t0 = -1.0, None, 0, time.time()
    for epoch in range(args.epochs):
        net.train()
        order = train[:]
        train_ds.rng.shuffle(order)
        sums = [0.0, 0.0]
        for b in range(0, len(order), args.batch):
            x, heat_t, box_t, weight = train_ds.batch(order[b : b + args.batch])
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            logits, ltrb = net(x)
            hm_l, reg_l = losses(logits, ltrb, heat_t, box_t, weight)
            loss = hm_l + 5.0 * reg_l
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            sums[0] += hm_l.item()
            sums[1] += reg_l.item()
            step += 1
        rec = {
            "epoch": epoch + 1,
            "hm_loss": sums[0] / steps_per_epoch,
            "giou_loss": sums[1] / steps_per_epoch,
            "lr": lr_at(step),
            "elapsed_s": round(time.time() - t0, 1),
        }
        if (epoch + 1) % args.eval_every == 0 or epoch + 1 == args.epochs:
            m = evaluate(run, eval_ds, val, args.threshold)
            rec["val"] = m
            # model selection on val only; test is never looked at during training
            if m["map50"] > best:
                best = m["map50"]
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
                rec["best"] = True
        out_of_time = time.time() - t0 >= budget_s
        if out_of_time and "val" not in rec:
            rec["val"] = m = evaluate(run, eval_ds, val, args.threshold)
            if m["map50"] > best:
                best = m["map50"]
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
                rec["best"] = True
        print(json.dumps(rec), flush=True)
        log.write(json.dumps(rec) + "\n")
        log.flush()
        if out_of_time:
            break
    train_s = time.time() - t0
    net.load_state_dict(best_state)
    val_m = evaluate(run, eval_ds, val, args.threshold)
    test_m = evaluate(run, eval_ds, test, args.threshold)
    torch.save(net.state_dict(), os.path.join(args.out, "tree_detector.pt"))

    onnx_path = os.path.join(args.out, "tree_detector.onnx")
    export(net, onnx_path)
    ort_m = check_onnx(onnx_path, eval_ds, test, args.threshold)
    metrics = {
        "train_images": len(train),
        "val": val_m,
        "test": test_m,
        "test_onnxruntime": ort_m,
        "threshold": args.threshold,
        "epochs": epoch + 1,
        "train_seconds": round(train_s),
        "threads": args.threads,
        "parameters": sum(p.numel() for p in net.parameters()),
        "onnx_bytes": os.path.getsize(onnx_path),
    }
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    print(json.dumps(metrics, indent=2), flush=True)


def export(net, path):
    net.eval()
    model = Exported(net)
    dummy = torch.zeros(1, 3, INPUT, INPUT)
    torch.onnx.export(
        model, (dummy,), path, input_names=["image"], output_names=["heat", "ltrb"], opset_version=17, dynamo=False
    )


def check_onnx(path, ds, names, threshold):
    """The exported file, run by onnxruntime, must score like the PyTorch model."""
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])

    def run(x):
        heat, ltrb = sess.run(None, {"image": x.numpy()})
        return torch.from_numpy(heat), torch.from_numpy(ltrb)

    return evaluate(run, ds, names, threshold)


if __name__ == "__main__":
    main()
