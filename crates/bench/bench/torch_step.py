#!/usr/bin/env python3
"""PyTorch twins of the steps asor-kernels-bench times (crates/bench/src):
`--net vae` the kernels' VAE fixture (fixtures.rs), `--net ea` and
`--net na` the real joint training steps of `asor train --method asor-ea`
and `--method no-attention` (real.rs: asor-model's networks, nets.rs, and
losses, model.rs `AsorModel::losses`), at width 32, d_z 64, 64x64 frames.

Prints '# ...' info lines, 'PARAMS <n>' (the benchmark leaves the PyTorch
column out when n differs from the trainable variables of the network it
times), then 'MEDIAN_S <seconds>', or with --serve 'READY' and one
'T <wall> <cpu>' line per 'step' line on stdin; prints TORCH_MISSING and
exits 3 when torch cannot be imported. Keep layers, shapes and losses in
sync with crates/model.
"""
import argparse
import math
import statistics
import sys
import time

try:
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
except Exception as e:  # torch absent or broken
    print(f"TORCH_MISSING {e}")
    sys.exit(3)

SLOPE = 0.2
EPS = 2e-5


def lrelu(x):
    return F.leaky_relu(x, SLOPE)


class Vae(nn.Module):
    def __init__(self, w):
        super().__init__()
        ch = [3, w, 2 * w, 4 * w, 8 * w]
        self.enc = nn.ModuleList([nn.Conv2d(ch[i], ch[i + 1], 4, 2, 1) for i in range(4)])
        self.dec = nn.ModuleList([nn.ConvTranspose2d(ch[4 - i], ch[3 - i], 4, 2, 1) for i in range(4)])
        self.enc_fc = nn.Linear(8 * w * 16, 64)
        self.dec_fc = nn.Linear(64, 8 * w * 16)
        self.w = w

    def loss(self, x):
        h = x
        for c in self.enc:
            h = lrelu(c(h))
        z = self.enc_fc(h.flatten(1))
        h = F.relu(self.dec_fc(z)).reshape(x.shape[0], 8 * self.w, 4, 4)
        for i, d in enumerate(self.dec):
            h = d(h)
            h = torch.tanh(h) if i == 3 else F.relu(h)
        return F.mse_loss(h, x)


class Cbl(nn.Module):
    def __init__(self, cin, cout, k, s, p):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, s, p)
        self.bn = nn.BatchNorm2d(cout, eps=EPS)

    def forward(self, x):
        return lrelu(self.bn(self.conv(x)))


class Trunk(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.dc1 = nn.Conv2d(3, w, 3, 2, 1)
        self.dc1_ = nn.Conv2d(w, w, 3, 1, 1)
        self.dc2 = Cbl(w, 2 * w, 3, 2, 1)
        self.dc2_ = Cbl(2 * w, 2 * w, 3, 1, 1)
        self.dc2p = Cbl(2 * w, 2 * w, 3, 1, 1)
        self.dc3 = Cbl(2 * w, 4 * w, 3, 2, 1)
        self.dc3_ = Cbl(4 * w, 4 * w, 3, 1, 1)
        self.dc3p = Cbl(4 * w, 4 * w, 3, 1, 1)

    def forward(self, x):
        h = lrelu(self.dc1(x))
        h = lrelu(self.dc1_(h))
        h2 = self.dc2(h)
        h2_ = self.dc2_(h2)
        h2pp = h2_ + self.dc2p(h2_)
        h3 = self.dc3(h2pp)
        return self.dc3_(h3) + self.dc3p(h3)


class BnBeta(nn.Module):
    """Batch norm with a learned beta and no gamma (Chainer `use_gamma=False`,
    asor-model's `Bn::new(.., false)`): gamma is 1 and no parameter, so the
    layer trains `c` numbers, as the Rust one (a frozen `weight` would still
    be counted among the parameters)."""

    def __init__(self, c):
        super().__init__()
        self.beta = nn.Parameter(torch.zeros(c))
        self.register_buffer("running_mean", torch.zeros(c))
        self.register_buffer("running_var", torch.ones(c))

    def forward(self, x):
        return F.batch_norm(x, self.running_mean, self.running_var, None, self.beta, self.training, 0.1, EPS)


def normalize(x):
    # layers.rs `normalize`: each row over (sqrt(sum x^2 + 1e-12) + 1e-5).
    return x / (((x * x).sum(dim=1, keepdim=True) + 1e-12).sqrt() + 1e-5)


class Attention(nn.Module):
    """nets.rs `Attention` (`att.`; no local classifier, as the `cpu` preset)."""

    def __init__(self, w, dz, threshold=0.5):
        super().__init__()
        c4 = 8 * w
        self.trunk = Trunk(w)
        self.dc4 = Cbl(4 * w, c4, 3, 1, 1)
        self.v0 = nn.Conv2d(c4, c4, 1, bias=False)  # fc_video0
        self.v0_bn = BnBeta(c4)
        self.v1 = nn.Conv2d(c4, dz, 1, bias=False)  # fc_video1
        self.v1_bn = BnBeta(dz)
        self.v2 = nn.Conv2d(dz, dz, 1)  # fc_video2
        self.t0 = nn.Linear(13, dz, bias=False)  # fc_text0
        self.t0_bn = nn.BatchNorm1d(dz, eps=EPS)
        self.t1 = nn.Linear(dz, dz)  # fc_text1
        self.mix_bn = BnBeta(dz)
        self.mix = nn.Conv2d(dz, 1, 1)  # fc_mix0
        self.cls0 = nn.Linear(c4, 4 * w, bias=False)  # fc_cls0
        self.cls_bn = nn.BatchNorm1d(4 * w, eps=EPS)
        self.fc5 = nn.Linear(4 * w, 9)
        self.fc6 = nn.Linear(4 * w, 6)
        self.threshold = threshold

    def forward(self, x, task):
        h4 = self.dc4(self.trunk(x))
        n, c4, a, _ = h4.shape
        f = lrelu(self.v0_bn(self.v0(h4)))
        f = lrelu(self.v1_bn(self.v1(f)))
        f3 = self.v2(f)
        s = lrelu(self.t0_bn(self.t0(task)))
        s2 = self.t1(s)[:, :, None, None]
        m3 = torch.tanh(self.mix_bn(f3 + s2))
        logit = self.mix(m3).reshape(n, a * a)
        p = torch.sigmoid(logit)
        hard = torch.clamp(100 * normalize(F.relu(p - self.threshold)), 0.0, 1.0)
        # MaskGrad::StraightThrough (the benchmark's recipe): the hard mask
        # forward, sigmoid's gradient backward.
        mask = hard.detach() + (p - p.detach())
        feat = torch.bmm(h4.reshape(n, c4, a * a), mask[:, :, None])[:, :, 0]
        c = self.cls_bn(lrelu(self.cls0(feat)))
        return mask, self.fc5(c), self.fc6(c)


class Encoder(nn.Module):
    """nets.rs `Encoder` (`enc.`; no task map: that is ASOR-IA's)."""

    def __init__(self, w, dz, size):
        super().__init__()
        flat = 8 * w * (size // 16) ** 2
        self.trunk = Trunk(w)
        self.dc4 = Cbl(4 * w, 8 * w, 3, 2, 1)
        self.mean = nn.Linear(flat, dz)
        self.var = nn.Linear(flat, dz)

    def forward(self, x, noise):
        h = self.dc4(self.trunk(x)).flatten(1)
        mean = self.mean(h)
        log_std = torch.tanh(self.var(h))
        return mean + torch.exp(log_std) * noise, mean, log_std


class Dbr(nn.Module):
    def __init__(self, cin, cout, k, s, p):
        super().__init__()
        self.deconv = nn.ConvTranspose2d(cin, cout, k, s, p)
        self.bn = nn.BatchNorm2d(cout, eps=EPS)

    def forward(self, x):
        return F.relu(self.bn(self.deconv(x)))


class Generator(nn.Module):
    """nets.rs `Generator` (`gen.`): `channels` 6 (frame + masked frame)
    with explicit attention, 3 without."""

    def __init__(self, w, dz, size, channels):
        super().__init__()
        a = size // 16
        ch = [8 * w, 4 * w, 2 * w, w]
        self.g1 = nn.Linear(dz, 8 * w * a * a)
        self.g1_bn = nn.BatchNorm1d(8 * w * a * a, eps=EPS)
        self.ups = nn.ModuleList([Dbr(ch[i], ch[i + 1], 2, 2, 0) for i in range(3)])
        self.res = nn.ModuleList([Dbr(ch[i + 1], ch[i + 1], 3, 1, 1) for i in range(2) for _ in range(2)])
        self.g4_ = Dbr(w, w, 3, 1, 1)
        self.g5 = nn.ConvTranspose2d(w, channels, 2, 2, 0)
        self.w, self.a = w, a

    def forward(self, z):
        h = F.relu(self.g1_bn(self.g1(normalize(z))))
        h = h.reshape(z.shape[0], 8 * self.w, self.a, self.a)
        for i in range(2):
            h = self.ups[i](h)
            h = h + self.res[2 * i](h)
            h = h + self.res[2 * i + 1](h)
        h = self.ups[2](h)
        h = self.g4_(h)
        return torch.tanh(self.g5(h))


class Discriminator(nn.Module):
    """nets.rs `Discriminator` (`dis.`): 3-channel frames."""

    def __init__(self, w, size):
        super().__init__()
        flat = 8 * w * (size // 16) ** 2
        self.dc1 = nn.Conv2d(3, w, 4, 2, 1)
        self.dc2 = Cbl(w, 2 * w, 4, 2, 1)
        self.dc2_ = Cbl(2 * w, 2 * w, 3, 1, 1)
        self.dc2p = Cbl(2 * w, 2 * w, 3, 1, 1)
        self.dc3 = Cbl(2 * w, 4 * w, 4, 2, 1)
        self.dc3_ = Cbl(4 * w, 4 * w, 3, 1, 1)
        self.dc3p = Cbl(4 * w, 4 * w, 3, 1, 1)
        self.dc4 = Cbl(4 * w, 8 * w, 4, 2, 1)
        self.dc5 = nn.Linear(flat, 9)
        self.dc6 = nn.Linear(flat, 6)

    def forward(self, x):
        h = lrelu(self.dc1(x))
        h = self.dc2(h)
        h = h + self.dc2_(h)
        h = h + self.dc2p(h)
        h3 = self.dc3(h)
        h = h3 + self.dc3_(h3)
        h = h + self.dc3p(h)
        h = self.dc4(h).flatten(1)
        return self.dc5(h), self.dc6(h), h3


class Lstm(nn.Module):
    def __init__(self, i, hd):
        super().__init__()
        self.up = nn.Linear(i, 4 * hd)
        self.lat = nn.Linear(hd, 4 * hd, bias=False)
        self.hd = hd

    def step(self, x, state):
        h, c = state
        g = self.up(x) + self.lat(h)
        a, i, f, o = g.split(self.hd, dim=1)
        c = torch.tanh(a) * torch.sigmoid(i) + torch.sigmoid(f) * c
        return torch.sigmoid(o) * torch.tanh(c), c


class Mdn(nn.Module):
    """nets.rs `Motor` (`mdn.`) and `Mixture::nll`."""

    def __init__(self, inp, hd, k):
        super().__init__()
        self.ln = nn.ModuleList([nn.LayerNorm(inp, eps=1e-6), nn.LayerNorm(inp + hd, eps=1e-6), nn.LayerNorm(inp + hd, eps=1e-6)])
        self.l = nn.ModuleList([Lstm(inp, hd), Lstm(inp + hd, hd), Lstm(inp + hd, hd)])
        self.mu = nn.Linear(3 * hd, 7 * k)
        self.sigma = nn.Linear(3 * hd, k)
        self.mixing = nn.Linear(3 * hd, k)
        self.hd, self.k = hd, k

    def step_loss(self, x, y, state):
        b = x.shape[0]
        state[0] = self.l[0].step(self.ln[0](x), state[0])
        state[1] = self.l[1].step(self.ln[1](torch.cat([x, state[0][0]], 1)), state[1])
        state[2] = self.l[2].step(self.ln[2](torch.cat([x, state[1][0]], 1)), state[2])
        fh = torch.cat([state[0][0], state[1][0], state[2][0]], 1)
        mu = self.mu(fh).reshape(b, 7, self.k)
        sigma = F.softplus(self.sigma(fh)) + 1e-4
        log_pi = F.log_softmax(self.mixing(fh), dim=-1)
        d2 = ((mu - y[:, :, None]) ** 2).sum(1)
        var = sigma**2
        ll = -0.5 * d2 / var + log_pi - 3.5 * torch.log(2 * math.pi * var)
        return -torch.logsumexp(ll, dim=-1).mean()


def interp(x, size):
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=True)


class Asor:
    """The networks and one joint training step of `asor train --method
    asor-ea` (`ea`: attention, 6-channel generator, the five ASOR streams
    O_D, O_DA, O_EA, O_EAC, O_RC) or `--method no-attention` (`na`: no
    attention, 3-channel generator, O_D only), as model.rs `AsorModel::losses`
    computes it with the benchmark's options (straight-through mask, the
    masked-frame term cut from the attention; every term at full weight).
    `per` images a stream: `per // seq` sequences of `seq` frames."""

    def __init__(self, method, w, dz, size, per, seq, hidden=100, mixtures=10):
        if method not in ("ea", "na"):
            raise ValueError(f"unknown method {method!r} (ea, na)")
        ea = method == "ea"
        self.ea = ea
        self.ns = 5 if ea else 1
        self.att = Attention(w, dz) if ea else None
        self.enc = Encoder(w, dz, size)
        self.gen = Generator(w, dz, size, 6 if ea else 3)
        self.dis = Discriminator(w, size)
        self.mdn = Mdn(17 + dz, hidden, mixtures)
        self.n, self.seq, self.dz, self.size = per, seq, dz, size
        n, ns = per, self.ns
        self.x = torch.rand(ns * n, 3, size, size) * 2 - 1
        t13 = torch.zeros(n, 13)
        t17 = torch.zeros(n, 17)
        obj = torch.zeros(n, dtype=torch.long)
        col = torch.zeros(n, dtype=torch.long)
        for i in range(n):
            s = i // seq
            o, c, t = s % 8, s % 5, s % 4
            t13[i, o] = 1
            t13[i, 8 + c] = 1
            t17[i, t] = 1
            t17[i, 4 + o] = 1
            t17[i, 12 + c] = 1
            obj[i] = o + 1
            col[i] = c + 1
        self.task13 = t13.repeat(ns, 1)
        self.task17 = t17
        self.obj = obj.repeat(ns)
        self.col = col.repeat(ns)
        self.zeros = torch.zeros(ns * n, dtype=torch.long)
        self.joints = torch.rand(n // seq, seq, 7)
        self.noise = torch.randn(ns * n, dz)
        self.prior_z = torch.rand(n, dz) * 2 - 1

    def modules(self):
        """(name, network) as asor-model prefixes their variables."""
        out = [("att", self.att)] if self.att is not None else []
        return out + [("enc", self.enc), ("gen", self.gen), ("dis", self.dis), ("mdn", self.mdn)]

    def parameters(self):
        # Every network's, the discriminator's included (the count the
        # benchmark checks against asor-model's trainable variables).
        for _, m in self.modules():
            yield from m.parameters()

    def net_params(self):
        """Everything but D: the trainer's `opt_net`."""
        return [p for k, m in self.modules() if k != "dis" for p in m.parameters()]

    def cut_params(self):
        """The variables the cut masked-frame term trains (`Losses::net_grads`:
        all but `att.`; of those only the encoder's and the generator's are
        on its path)."""
        return [p for m in (self.enc, self.gen) for p in m.parameters()]

    def mdn_loss(self, z):
        # model.rs `motor_loss`: a zero state for every call.
        s, t = self.n // self.seq, self.seq
        hd = self.mdn.hd
        state = [(torch.zeros(s, hd), torch.zeros(s, hd)) for _ in range(3)]
        z = z.reshape(s, t, self.dz)
        task = self.task17.reshape(s, t, 17)
        total = 0
        for step in range(t - 1):
            x = torch.cat([task[:, step], z[:, step]], 1)
            total = total + self.mdn.step_loss(x, self.joints[:, step + 1], state)
        return total / (t - 1)

    def losses(self):
        """(net, rec_att_cut or None, dis): model.rs `Losses`."""
        n, s, ns = self.n, self.size, self.ns
        x = self.x
        part = lambda t, i: t[i * n : (i + 1) * n]  # noqa: E731
        # Streams: ea D=0, DA=1, EA=2, EAC=3, RC=4; na D=0.
        pairs = [(0, 0), (1, 0), (2, 2), (3, 2)] if self.ea else [(0, 0)]
        real_idx = [0, 2] if self.ea else [0]
        motor_streams = [0, 1] if self.ea else [0]
        if self.ea:
            a = s // 8
            mask, a_obj, a_col = self.att(x, self.task13)
            up = interp(mask.reshape(ns * n, 1, a, a), s)
            masked = x * up
        else:
            masked = x
        z, mean, log_std = self.enc(masked, self.noise)
        out = self.gen(z)
        rec = out[:, :3]
        normer = s * s * 3 * 60
        kl = 0.5 * (mean**2 + torch.exp(2 * log_std) - 2 * log_std - 1).sum()
        prior = kl / (ns * 5 * normer)
        rec_loss = sum(F.mse_loss(part(rec, i), part(x, j)) for i, j in pairs) / len(pairs)
        reals = [part(x, i) for i in real_idx]
        d_obj, d_col, h3 = self.dis(torch.cat([rec] + reals))
        real_feat = lambda j: part(h3, ns + real_idx.index(j))  # noqa: E731
        feature = sum(F.mse_loss(part(h3, i), real_feat(j)) for i, j in pairs) / len(pairs)
        gd = (F.cross_entropy(d_obj[: ns * n], self.obj) + F.cross_entropy(d_col[: ns * n], self.col)) / 2
        motor = sum(self.mdn_loss(part(z, i)) for i in motor_streams) / len(motor_streams)
        net = 10 * prior + 6 * feature + 200 * rec_loss + gd / n + 0.2 * motor
        cut = None
        if self.ea:
            l1 = mask.sum() / (ns * n * a * a)
            cls = (F.cross_entropy(a_obj, self.obj) + F.cross_entropy(a_col, self.col)) / 2
            sim = F.mse_loss(part(masked, 0), part(masked, 1)) + F.mse_loss(part(masked, 2), part(masked, 3))
            net = net + 2 * l1 + cls + 10 * sim
            rec_att = out[:, 3:]
            cut = 100 * sum(F.mse_loss(part(rec_att, i), part(masked, i).detach()) for i, _ in pairs) / len(pairs)
        # L_D on detached fakes, the prior's samples among them (a second
        # generator pass and a second discriminator pass).
        noise_img = self.gen(self.prior_z)[:, :3].detach()
        nr = len(reals)
        j_obj, j_col, _ = self.dis(torch.cat([rec.detach()] + reals + [noise_img]))
        zeros = self.zeros
        fake = (F.cross_entropy(j_obj[: ns * n], zeros) + F.cross_entropy(j_col[: ns * n], zeros)) / 2
        off = (ns + nr) * n
        noise_l = (F.cross_entropy(j_obj[off : off + n], zeros[:n]) + F.cross_entropy(j_col[off : off + n], zeros[:n])) / 2
        real = (
            F.cross_entropy(j_obj[ns * n : off], self.obj[: nr * n]) + F.cross_entropy(j_col[ns * n : off], self.col[: nr * n])
        ) / 2
        dis = (fake + noise_l + 10 * real) / n
        return net, cut, dis


def layer_list(net):
    """The convolutions of `net` ('vae', 'vae64'; 'ea' and 'na' both give the
    ASOR-EA table, as layers.rs `run(0)` does), as asor-kernels-bench --layers
    lists them: (runs per step, kind, n, c_in, c_out, k, s, p, input size, input needs grad)."""
    out = []

    def conv(n, ci, co, k, s, p, h, dx=True, t=1):
        out.append((t, "conv", n, ci, co, k, s, p, h, dx))

    def deconv(n, ci, co, k, s, p, h, t=1):
        out.append((t, "deconv", n, ci, co, k, s, p, h, True))

    if net in ("vae", "vae64"):
        w = 32 if net == "vae" else 64
        ch = [3, w, 2 * w, 4 * w, 8 * w]
        for i in range(4):
            conv(32, ch[i], ch[i + 1], 4, 2, 1, 64 >> i, dx=i > 0)
        for i in range(4):
            deconv(32, ch[4 - i], ch[3 - i], 4, 2, 1, 4 << i)
        return out
    n, nd, w = 40, 56, 32
    for dx1 in (False, True):
        conv(n, 3, w, 3, 2, 1, 64, dx1)
        conv(n, w, w, 3, 1, 1, 32)
        conv(n, w, 2 * w, 3, 2, 1, 32)
        conv(n, 2 * w, 2 * w, 3, 1, 1, 16, t=2)
        conv(n, 2 * w, 4 * w, 3, 2, 1, 16)
        conv(n, 4 * w, 4 * w, 3, 1, 1, 8, t=2)
    conv(n, 4 * w, 8 * w, 3, 1, 1, 8)
    conv(n, 4 * w, 8 * w, 3, 2, 1, 8)
    deconv(n, 8 * w, 4 * w, 2, 2, 0, 4)
    deconv(n, 4 * w, 4 * w, 3, 1, 1, 8, t=2)
    deconv(n, 4 * w, 2 * w, 2, 2, 0, 8)
    deconv(n, 2 * w, 2 * w, 3, 1, 1, 16, t=2)
    deconv(n, 2 * w, w, 2, 2, 0, 16)
    deconv(n, w, w, 3, 1, 1, 32)
    deconv(n, w, 6, 2, 2, 0, 32)
    conv(nd, 6, w, 4, 2, 1, 64, t=2)
    conv(nd, w, 2 * w, 4, 2, 1, 32, t=2)
    conv(nd, 2 * w, 2 * w, 3, 1, 1, 16, t=4)
    conv(nd, 2 * w, 4 * w, 4, 2, 1, 16, t=2)
    conv(nd, 4 * w, 4 * w, 3, 1, 1, 8, t=4)
    conv(nd, 4 * w, 8 * w, 4, 2, 1, 8, t=2)
    return out


def layers(net, runs):
    """Per-layer forward and forward + backward times (ms, medians), like asor-kernels-bench --layers."""
    print(f"== per-layer times, {net} (median of {runs}, ms; xN = runs per step)")
    tot = [0.0, 0.0]
    for t, kind, n, ci, co, k, s, p, h, dx in layer_list(net):
        x = torch.randn(n, ci, h, h, requires_grad=dx)
        if kind == "conv":
            w = torch.randn(co, ci, k, k, requires_grad=True)
            fn = lambda: F.conv2d(x, w, b, s, p)  # noqa: E731
        else:
            w = torch.randn(ci, co, k, k, requires_grad=True)
            fn = lambda: F.conv_transpose2d(x, w, b, s, p)  # noqa: E731
        b = torch.randn(co, requires_grad=True)
        g = torch.randn_like(fn())

        def fb():
            fn().backward(g)

        med = []
        for f in (fn, fb):
            f()
            ts = []
            for _ in range(runs):
                a = time.perf_counter()
                f()
                ts.append(time.perf_counter() - a)
            med.append(statistics.median(ts) * 1e3)
        tot[0] += t * med[0]
        tot[1] += t * med[1]
        print(f"   {kind:<6} {ci:>4}->{co:<4} k{k}s{s}p{p} n{n} in {h:>3} x{t}  fwd {med[0]:7.2f}  fwd+bwd {med[1]:7.2f}")
    print(f"   total (x runs per step) fwd {tot[0]:.1f}  fwd+bwd {tot[1]:.1f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--net", default="vae", help="vae (the VAE fixture), ea (the ASOR-EA step), na (the no-attention step)")
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--dz", type=int, default=64, help="latent size of the ea / na steps")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--per-stream", type=int, default=8, help="images a stream of the ea / na steps (a multiple of 4)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--layers", action="store_true", help="time each convolution of --net on its own")
    ap.add_argument("--serve", action="store_true", help="after a warm-up step, print READY and run one timed step per 'step' line on stdin")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads")
    if a.layers:
        layers(a.net if a.net != "vae" or a.width == 32 else "vae64", a.runs)
        return
    if a.net == "vae":
        net = Vae(a.width)
        x = torch.rand(a.batch, 3, 64, 64) * 2 - 1
        opt = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=1e-5)

        def step():
            opt.zero_grad(set_to_none=True)
            net.loss(x).backward()
            opt.step()
    elif a.net in ("ea", "na"):
        m = Asor(a.net, a.width, a.dz, 64, a.per_stream, 4)
        opt_net = torch.optim.AdamW(m.net_params(), lr=1e-5, weight_decay=1e-5)
        opt_dis = torch.optim.AdamW(m.dis.parameters(), lr=1e-5, weight_decay=1e-5)
        cut_params = m.cut_params()

        def step():
            opt_net.zero_grad(set_to_none=True)
            opt_dis.zero_grad(set_to_none=True)
            net, cut, dis = m.losses()
            if cut is None:
                net.backward()
            else:
                # Losses::net_grads: the masked-frame term trains every
                # network but the attention (a second backward pass).
                net.backward(retain_graph=True)
                for p, g in zip(cut_params, torch.autograd.grad(cut, cut_params)):
                    if p.grad is None:
                        p.grad = g
                    else:
                        p.grad.add_(g)
            opt_net.step()
            # D's own loss on detached fakes; D grads from the net loss are dropped.
            opt_dis.zero_grad(set_to_none=True)
            dis.backward()
            opt_dis.step()

        parts = ", ".join(f"{k} {sum(p.numel() for p in mod.parameters())}" for k, mod in m.modules())
        print(f"# twin parameters by network: {parts}")
    else:
        print(f"unknown --net {a.net} (vae, ea, na)", file=sys.stderr)
        sys.exit(2)

    model = net if a.net == "vae" else m
    # The Rust side checks this against the network it times: a twin that
    # drifted from asor-model's real networks is not compared.
    print(f"PARAMS {sum(p.numel() for p in model.parameters())}", flush=True)
    step()
    if a.serve:
        # Interleaved timing: the Rust benchmark alternates its own steps with
        # ours, so both see the same machine load.
        print("READY", flush=True)
        for line in sys.stdin:
            if line.strip() != "step":
                break
            t, c = time.perf_counter(), time.process_time()
            step()
            print(f"T {time.perf_counter() - t:.6f} {time.process_time() - c:.6f}", flush=True)
        return
    times = []
    c0 = time.process_time()
    for _ in range(a.runs):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    cpu = (time.process_time() - c0) / a.runs
    print("# runs: " + " ".join(f"{t:.3f}" for t in times) + f"  (CPU s/step {cpu:.3f})")
    print(f"MEDIAN_S {statistics.median(times):.6f}")


if __name__ == "__main__":
    main()
